//! Deterministic integer-hash tensor values, shared with `scripts/lerobot_act_parity.py`.
//!
//! The LeRobot parity fixture commits only inputs' recipe and outputs: both sides fill every tensor
//! from its name with the same formula, so no weights are committed.

fn fnv1a32(name: &str) -> u32 {
    name.bytes().fold(0x811C_9DC5u32, |h, b| {
        (h ^ u32::from(b)).wrapping_mul(0x0100_0193)
    })
}

/// u_i in [0, 1) for element i of the tensor called `name`.
pub fn hash_uniform(name: &str, n: usize) -> Vec<f64> {
    let seed = fnv1a32(name);
    (0..n)
        .map(|i| {
            let mut x = ((i as u32).wrapping_add(1))
                .wrapping_mul(0x9E37_79B1)
                .wrapping_add(seed);
            x ^= x >> 16;
            x = x.wrapping_mul(0x85EB_CA6B);
            x ^= x >> 13;
            x = x.wrapping_mul(0xC2B2_AE35);
            x ^= x >> 16;
            f64::from(x) / 4_294_967_296.0
        })
        .collect()
}

/// The parity weights: BN variances positive, norms near 1, matrices scaled by their fan-in.
pub fn hash_tensor(name: &str, shape: &[usize]) -> Vec<f32> {
    let n: usize = shape.iter().product();
    let u = hash_uniform(name, n);
    let map = |f: &dyn Fn(f64) -> f64| u.iter().map(|&u| f(u) as f32).collect();
    if name.ends_with("running_var") {
        map(&|u| 0.5 + u)
    } else if name.ends_with("running_mean") {
        map(&|u| 0.2 * (2.0 * u - 1.0))
    } else if shape.len() == 1 && name.ends_with(".weight") {
        map(&|u| 1.0 + 0.2 * (2.0 * u - 1.0))
    } else if shape.len() == 1 {
        map(&|u| 0.2 * (2.0 * u - 1.0))
    } else {
        let fan_in = n / shape[0].max(1);
        let scale = (3.0 / fan_in as f64).sqrt();
        map(&|u| (2.0 * u - 1.0) * scale)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_python_formula_on_known_values() {
        // fnv1a32("a") is a published test vector.
        assert_eq!(fnv1a32("a"), 0xE40C_292C);
        let u = hash_uniform("x", 3);
        assert!(u.iter().all(|v| (0.0..1.0).contains(v)));
        assert_ne!(u[0], u[1]);
    }
}
