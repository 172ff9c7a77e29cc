//! A recorded LeRobot episode played as the camera, at the dataset's frame rate: benches and tests
//! of the UR5e rig without an endoscope, and the review of what a policy does on recorded frames.

use std::path::Path;
use std::time::Duration;

use surgmoe_models::dataset::Dataset;

use crate::clock::Stamp;
use crate::frame::Frame;
use crate::rig::{Camera, RigError};

/// Plays one episode's stereo frames in real time; loops when asked to.
#[derive(Debug)]
pub struct ReplayCamera {
    dataset: Dataset,
    frames: Vec<usize>,
    period: Duration,
    looping: bool,
    next: u64,
    started: Option<Stamp>,
}

impl ReplayCamera {
    /// Episode `episode` of the dataset at `root`.
    pub fn open(root: &Path, episode: usize, looping: bool) -> Result<ReplayCamera, RigError> {
        let dataset = Dataset::open(root)
            .map_err(|e| RigError::Camera(format!("cannot open the replay dataset: {e}")))?;
        let episodes = dataset.episodes.len();
        if episode >= episodes {
            return Err(RigError::Camera(format!(
                "{} has {episodes} episodes; there is no episode {episode}",
                root.display()
            )));
        }
        let frames = dataset.frames_of(&[episode]);
        if frames.is_empty() {
            return Err(RigError::Camera(format!("episode {episode} has no frames")));
        }
        let fps = dataset.info.fps.max(1);
        Ok(ReplayCamera {
            dataset,
            frames,
            period: Duration::from_secs_f64(1.0 / f64::from(fps)),
            looping,
            next: 0,
            started: None,
        })
    }

    pub fn frames(&self) -> usize {
        self.frames.len()
    }
}

impl Camera for ReplayCamera {
    fn next_frame(
        &mut self,
        timeout: Duration,
        now: &dyn Fn() -> Stamp,
    ) -> Result<Option<Frame>, RigError> {
        let position = usize::try_from(self.next).unwrap_or(usize::MAX);
        let slot = if self.looping {
            position % self.frames.len()
        } else if position < self.frames.len() {
            position
        } else {
            // The episode is over: no more frames (a live loop then sees a camera stall).
            std::thread::sleep(timeout);
            return Ok(None);
        };
        let started = *self.started.get_or_insert_with(now);
        let due = started.after(self.period * u32::try_from(self.next).unwrap_or(u32::MAX));
        let t = now();
        if due > t {
            let wait = due.since(t);
            if wait > timeout {
                std::thread::sleep(timeout);
                return Ok(None);
            }
            std::thread::sleep(wait);
        }
        let (left, right) = self
            .dataset
            .images(self.frames[slot])
            .map_err(|e| RigError::Camera(e.to_string()))?;
        let frame = Frame::stereo(self.next, now(), left, right);
        self.next += 1;
        Ok(Some(frame))
    }
}
