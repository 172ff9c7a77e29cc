//! Loading LeRobot ACT weights into our ACT baseline.
//!
//! LeRobot's `action_head` is one Linear(D -> 4) over (dx, dy, dz, gripper); ours is the same map
//! split in two (`action_head` D -> 3, `gripper_head` D -> 1, whose output is a logit). Legacy
//! checkpoints also carry normalisation buffers inside the model file; they are not weights.

use std::collections::HashMap;

use candle_core::Tensor;

use crate::error::Result;

/// Converts a LeRobot ACT `model.safetensors` tensor map to our names.
pub fn import_act_tensors(mut tensors: HashMap<String, Tensor>) -> Result<HashMap<String, Tensor>> {
    tensors.retain(|name, _| !(name.starts_with("normalize_") || name.starts_with("unnormalize_")));
    if !tensors.contains_key("model.gripper_head.weight")
        && let (Some(w), Some(b)) = (
            tensors.remove("model.action_head.weight"),
            tensors.remove("model.action_head.bias"),
        )
    {
        // A scalar or one-row head is left as is for the loader to report as mis-shaped.
        let rows = w.dims().first().copied().unwrap_or(0);
        if rows >= 2 && b.dims().first() == Some(&rows) {
            tensors.insert("model.action_head.weight".into(), w.narrow(0, 0, rows - 1)?);
            tensors.insert("model.action_head.bias".into(), b.narrow(0, 0, rows - 1)?);
            tensors.insert(
                "model.gripper_head.weight".into(),
                w.narrow(0, rows - 1, 1)?,
            );
            tensors.insert("model.gripper_head.bias".into(), b.narrow(0, rows - 1, 1)?);
        } else {
            tensors.insert("model.action_head.weight".into(), w);
            tensors.insert("model.action_head.bias".into(), b);
        }
    }
    Ok(tensors)
}
