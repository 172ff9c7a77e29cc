//! Request and response bodies of the REST API under `/api`.

use serde::{Deserialize, Serialize};

use crate::message::ErrorCode;

/// `GET /api/health`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct HealthResponse {
    /// Always `"ok"` when the server answers.
    pub status: String,
    /// Version of the `surgmoe` binary.
    pub version: String,
    /// Version of the WebSocket protocol the server speaks.
    pub protocol_version: u32,
    /// Seconds since the server started.
    pub uptime_s: f64,
    /// The stereo source its live loop runs on (what a new roll-out must ask for); absent when it
    /// runs no rig.
    #[serde(default)]
    pub source: Option<StereoSourceKind>,
    /// What enables motion on its live loop; absent when it runs no rig.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deadman: Option<DeadmanKind>,
    /// The pictures `/ws/stream` can carry here (`jpeg` always; `h264` where the server has an
    /// H.264 encoder).
    #[serde(default = "jpeg_only")]
    pub video_codecs: Vec<crate::video::VideoCodec>,
}

fn jpeg_only() -> Vec<crate::video::VideoCodec> {
    vec![crate::video::VideoCodec::Jpeg]
}

/// What enables motion: the console's control (pointer, deadman key or foot switch) or a
/// three-position enabling device on the robot's safety inputs, which then takes precedence.
/// `surgmoe serve --robot` needs one named (`--deadman`): the software one only explicitly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum DeadmanKind {
    Software,
    EnablingDevice,
}

impl DeadmanKind {
    /// As the config and the flag spell it.
    pub const fn name(self) -> &'static str {
        match self {
            DeadmanKind::Software => "software",
            DeadmanKind::EnablingDevice => "enabling_device",
        }
    }
}

/// `GET /api/whoami`: who the bearer token belongs to.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct WhoAmIResponse {
    pub user: String,
    pub role: crate::message::Role,
}

/// The states of a roll-out (DESIGN.md §7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum RolloutState {
    /// Created, nothing has happened yet.
    Idle,
    /// Waiting for the operator's approval; the robot does not move.
    AwaitingApproval,
    /// Approved, deadman held: the policy drives the robot.
    Running,
    /// Approved but the deadman is released or heartbeats are stale: the robot holds still.
    Held,
    /// Ended normally (stopped or finished).
    Completed,
    /// Ended by an operator's or supervisor's abort.
    Aborted,
    /// Ended by a fault; a new roll-out and a fresh approval are needed.
    Faulted,
}

impl RolloutState {
    /// The roll-out has ended and never moves again.
    pub const fn is_terminal(self) -> bool {
        matches!(
            self,
            RolloutState::Completed | RolloutState::Aborted | RolloutState::Faulted
        )
    }
}

/// Where the stereo frames of a roll-out come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum StereoSourceKind {
    /// The simulated phantom.
    Sim,
    /// A recorded episode played back.
    Replay,
    /// A live endoscope capture.
    Capture,
}

/// `POST /api/rollouts`: create a roll-out; it waits for approval before anything moves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct StartRolloutRequest {
    pub source: StereoSourceKind,
    /// Checkpoint name; the server's default policy when absent.
    #[serde(default)]
    pub policy: Option<String>,
    /// The roll-out completes by itself this long after its approval (at most an hour).
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 0.0, maximum = 3600.0))]
    pub max_duration_s: Option<f64>,
    /// Free text for the audit log.
    #[serde(default)]
    pub note: Option<String>,
}

/// `POST /api/rollouts/{id}/stop` and `/abort`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct EndRolloutRequest {
    /// Why, for the audit log and the console (1 to 500 characters, not all blank).
    #[cfg_attr(
        feature = "openapi",
        schema(min_length = 1, max_length = 500, pattern = r"\S")
    )]
    pub reason: String,
}

/// A roll-out as the API reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RolloutStatus {
    pub id: String,
    pub state: RolloutState,
    pub source: StereoSourceKind,
    pub policy: String,
    /// Unix time in milliseconds.
    pub created_at_ms: u64,
    pub approved_at_ms: Option<u64>,
    pub ended_at_ms: Option<u64>,
    /// Why it ended: stop reason, abort reason or fault.
    pub end_reason: Option<String>,
    /// Index of the episode it is recorded as.
    pub episode_index: Option<u64>,
    /// Stereo frames processed so far.
    pub frames: u64,
    /// What the roll-out waits for the operator to approve, while it awaits approval.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pending_approval: Option<PendingApproval>,
    /// Who acknowledged the fault this roll-out ended in, and why it is safe to go on (absent
    /// until then, and for a roll-out that did not fault).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fault_acknowledged: Option<FaultAcknowledgement>,
}

/// An operator's acknowledgement of a fault (`POST /api/rig/acknowledge`), as every console
/// shows it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FaultAcknowledgement {
    /// The operator's user name.
    pub by: String,
    pub reason: String,
    /// Unix time in milliseconds.
    pub at_ms: u64,
}

/// A request for the operator's approval: an approval must name it (`approval_id`), so a late
/// or retried approval cannot approve a later gate or another roll-out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct PendingApproval {
    /// 1 for the start, then one more for every gate of the roll-out.
    pub approval_id: u32,
    /// The phase whose entry waits; absent for the start.
    #[cfg_attr(feature = "openapi", schema(value_type = Option<String>, example = "retract"))]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phase: Option<crate::Phase>,
}

/// `POST /api/rollouts/{id}/approve`: the request for approval being approved.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ApproveRequest {
    /// The pending request's `approval_id` (`RolloutStatus.pending_approval`).
    #[serde(deserialize_with = "whole_u32")]
    pub approval_id: u32,
}

/// A `u32` written as any JSON number with a whole value (`2` or `2.0`: JSON Schema's
/// `integer` admits both, and clients generated from the OpenAPI document may send either).
fn whole_u32<'de, D: serde::Deserializer<'de>>(deserializer: D) -> Result<u32, D::Error> {
    struct Whole;
    impl serde::de::Visitor<'_> for Whole {
        type Value = u32;
        fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("a whole number from 0 to 4294967295")
        }
        fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<u32, E> {
            u32::try_from(v).map_err(|_| E::custom(format!("{v} is over 4294967295")))
        }
        fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<u32, E> {
            u32::try_from(v).map_err(|_| E::custom(format!("{v} is not from 0 to 4294967295")))
        }
        fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<u32, E> {
            if v.fract() == 0.0 && (0.0..=f64::from(u32::MAX)).contains(&v) {
                #[allow(
                    clippy::cast_possible_truncation,
                    clippy::cast_sign_loss,
                    reason = "checked: a whole number in u32's range"
                )]
                Ok(v as u32)
            } else {
                Err(E::custom(format!(
                    "{v} is not a whole number from 0 to 4294967295"
                )))
            }
        }
    }
    deserializer.deserialize_any(Whole)
}

/// `GET /api/rollouts`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RolloutList {
    pub rollouts: Vec<RolloutStatus>,
}

/// `GET /api/rollouts/{id}/events`: the supervisor's decisions in the roll-out, oldest first.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RolloutEvents {
    pub rollout_id: String,
    pub events: Vec<crate::message::SupervisorEventNotice>,
    /// Older events not kept in memory (the audit log has them all).
    pub dropped: u64,
}

/// A policy the server has loaded or can load.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ModelInfo {
    /// `expert`, or the checkpoint's name.
    pub name: String,
    /// `expert`, `moe_act` or `act`.
    pub kind: String,
    /// The checkpoint directory; absent for the scripted expert.
    pub path: Option<String>,
}

/// `GET /api/models`: the loaded policy and the checkpoints under the server's models directory.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ModelList {
    /// The policy the live loop runs; absent when the server runs no rig.
    pub loaded: Option<ModelInfo>,
    pub available: Vec<ModelInfo>,
}

/// How a recorded episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum EpisodeOutcome {
    /// The roll-out was stopped or finished.
    Completed,
    /// An operator or supervisor aborted it.
    Aborted,
    /// The supervisor faulted it.
    Faulted,
    /// The server stopped (or crashed) during it; committed from what was staged.
    Interrupted,
    /// Not a roll-out: a demonstration in a dataset.
    Demonstration,
    /// An evaluation trial that ran to its end without the task succeeding (`surgmoe eval
    /// record`; a live roll-out's outcome is how it ended, not whether the task succeeded).
    TaskFailed,
}

/// A recorded episode (one roll-out) or a dataset's demonstration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EpisodeSummary {
    /// `DATASET/INDEX`, the path the episode's routes take.
    pub id: String,
    /// The dataset's name (its directory's name).
    pub dataset: String,
    pub index: u64,
    pub frames: u64,
    pub fps: f64,
    pub duration_s: f64,
    /// The roll-out it records, its policy and when it was approved (Unix ms).
    pub rollout_id: Option<String>,
    pub policy: Option<String>,
    pub started_at_ms: Option<u64>,
    pub outcome: EpisodeOutcome,
    /// The recording carries the policy's predictions (phase probabilities, chunks).
    pub has_predictions: bool,
    /// A reviewer's flag on it (re-label, or leave out of training), when there is one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flag: Option<EpisodeFlag>,
}

/// Why a reviewer flagged an episode: the "flag for re-labelling / exclusion from training"
/// workflow of LeRobot's dataset visualizer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub enum FlagReason {
    /// Its phase labels are wrong and need another look.
    Relabel,
    /// It should not be trained on (a bad demonstration, a failed trial).
    Exclude,
}

impl FlagReason {
    pub const ALL: [FlagReason; 2] = [FlagReason::Relabel, FlagReason::Exclude];

    /// The reason as the API spells it.
    pub const fn key(self) -> &'static str {
        match self {
            FlagReason::Relabel => "relabel",
            FlagReason::Exclude => "exclude",
        }
    }

    /// The reason in words, completing "flagged to …".
    pub const fn describe(self) -> &'static str {
        match self {
            FlagReason::Relabel => "re-label its phases",
            FlagReason::Exclude => "leave it out of training",
        }
    }
}

/// The most characters a flag's note may have.
pub const MAX_FLAG_NOTE_CHARS: usize = 500;

/// A reviewer's flag on an episode, kept by the server (`--data-dir`) and audited.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EpisodeFlag {
    pub reason: FlagReason,
    /// Why, in the reviewer's words.
    pub note: String,
    /// Who flagged it.
    pub by: String,
    /// When, milliseconds since the Unix epoch.
    pub at_ms: u64,
}

/// `PUT /api/episodes/{dataset}/{index}/flag`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FlagRequest {
    pub reason: FlagReason,
    /// Why: required, at most [`MAX_FLAG_NOTE_CHARS`] characters.
    #[cfg_attr(feature = "openapi", schema(min_length = 1, max_length = 500))]
    pub note: String,
}

impl FlagRequest {
    /// The note trimmed, or why it is refused.
    pub fn checked_note(&self) -> Result<String, String> {
        let note = self.note.trim();
        if note.is_empty() {
            return Err("a flag needs a note saying why".to_owned());
        }
        let chars = note.chars().count();
        if chars > MAX_FLAG_NOTE_CHARS {
            return Err(format!(
                "the note has {chars} characters; at most {MAX_FLAG_NOTE_CHARS}"
            ));
        }
        if note.chars().any(|c| c.is_control() && c != '\n') {
            return Err("the note holds control characters".to_owned());
        }
        Ok(note.to_owned())
    }
}

/// `GET /api/episodes`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EpisodeList {
    pub episodes: Vec<EpisodeSummary>,
    /// The episode being recorded now: it is listed in `episodes` once its roll-out ends.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recording: Option<OpenRecording>,
    /// This server records every roll-out (`--record-dir`).
    #[serde(default)]
    pub records_rollouts: bool,
    /// The names of the datasets it serves (the recording's first).
    #[serde(default)]
    pub datasets: Vec<String>,
}

/// An episode the recorder has open (its roll-out has not ended).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct OpenRecording {
    /// The recording's dataset and the index the episode will have in it.
    pub dataset: String,
    pub index: u64,
    /// Frames recorded so far.
    pub frames: u64,
    /// The roll-out being recorded.
    pub rollout_id: Option<String>,
}

/// `GET /api/episodes/{dataset}/{index}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EpisodeDetail {
    pub summary: EpisodeSummary,
    /// Per-eye image size, pixels.
    pub width: u32,
    pub height: u32,
    /// How the images are stored: `jpeg` or `png`.
    pub image_format: String,
    /// The dataset's per-frame features.
    pub features: Vec<String>,
    pub end_reason: Option<String>,
    /// The supervisor's decisions during the roll-out, oldest first.
    pub events: Vec<crate::message::SupervisorEventNotice>,
    /// Frames the recorder could not keep up with.
    pub frames_dropped: u64,
}

/// `GET /api/episodes/{dataset}/{index}/saliency`: the AblationCAM overlays `surgmoe saliency`
/// wrote for the episode (none: an empty list).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EpisodeSaliency {
    /// The checkpoint explained.
    pub checkpoint: Option<String>,
    pub frames: Vec<SaliencyFrameSummary>,
}

/// One overlay: `GET /api/episodes/{dataset}/{index}/saliency/{frame}` is its PNG.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct SaliencyFrameSummary {
    /// Frame index within the episode.
    pub frame: u64,
    /// The dataset's phase label of the frame.
    pub label_phase: String,
    /// The gate's most probable phase (MoE-ACT only).
    pub gate_phase: Option<String>,
}

/// `GET /api/episodes/{dataset}/{index}/series`: one value per frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EpisodeSeries {
    pub fps: f64,
    /// Seconds from the episode's first frame.
    pub timestamp_s: Vec<f32>,
    /// Tip position in the camera frame, metres.
    pub tip_m: Vec<[f32; 3]>,
    pub gripper_closed: Vec<bool>,
    /// The recorded action: tip delta in the camera frame (m) and gripper command.
    pub action: Vec<[f32; 4]>,
    /// The labeller's phase ids (0 idle … 4 maintain tension).
    pub phase: Vec<u8>,
    /// Recordings: the gate's phase probabilities, the gripper probability and the roll-out
    /// state id per frame; absent for a demonstration.
    pub predicted_phase_probs: Option<Vec<[f32; crate::NUM_PHASES]>>,
    pub predicted_gripper_prob: Option<Vec<f32>>,
    pub supervisor_events: Option<Vec<u32>>,
    /// Recordings whose camera is known: per frame, the policy's chunk as the predicted tip
    /// path over the left image, normalised `[u, v]` (0..1 from the top-left; `None` behind the
    /// eye), as the live console draws it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub predicted_path_left: Option<Vec<Vec<Option<[f32; 2]>>>>,
}

/// The body of every non-2xx response under `/api`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ApiError {
    pub code: ErrorCode,
    pub message: String,
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::de::DeserializeOwned;
    #[cfg(target_arch = "wasm32")]
    use wasm_bindgen_test::wasm_bindgen_test as test;

    fn round_trip<T: Serialize + DeserializeOwned + PartialEq + std::fmt::Debug>(value: &T) {
        let text = serde_json::to_string(value).unwrap();
        assert_eq!(&serde_json::from_str::<T>(&text).unwrap(), value, "{text}");
    }

    fn status(state: RolloutState) -> RolloutStatus {
        RolloutStatus {
            id: "r-000002".to_owned(),
            state,
            source: StereoSourceKind::Replay,
            policy: "act-small".to_owned(),
            created_at_ms: 1,
            approved_at_ms: None,
            ended_at_ms: Some(3),
            end_reason: Some("operator stop".to_owned()),
            episode_index: None,
            frames: 0,
            pending_approval: Some(PendingApproval {
                approval_id: 2,
                phase: Some(crate::Phase::Retract),
            }),
            fault_acknowledged: None,
        }
    }

    #[test]
    fn every_dto_round_trips() {
        round_trip(&HealthResponse {
            status: "ok".to_owned(),
            version: "0.1.0".to_owned(),
            protocol_version: 1,
            uptime_s: 3.25,
            source: Some(StereoSourceKind::Sim),
            deadman: Some(DeadmanKind::EnablingDevice),
            video_codecs: vec![
                crate::video::VideoCodec::Jpeg,
                crate::video::VideoCodec::H264,
            ],
        });
        round_trip(&StartRolloutRequest {
            source: StereoSourceKind::Sim,
            policy: Some("moe-act-small".to_owned()),
            max_duration_s: Some(60.0),
            note: None,
        });
        round_trip(&EndRolloutRequest {
            reason: "done".to_owned(),
        });
        for state in [
            RolloutState::Idle,
            RolloutState::AwaitingApproval,
            RolloutState::Running,
            RolloutState::Held,
            RolloutState::Completed,
            RolloutState::Aborted,
            RolloutState::Faulted,
        ] {
            round_trip(&status(state));
        }
        round_trip(&RolloutList {
            rollouts: vec![status(RolloutState::Held)],
        });
        for outcome in [
            EpisodeOutcome::Completed,
            EpisodeOutcome::Aborted,
            EpisodeOutcome::Faulted,
            EpisodeOutcome::Interrupted,
            EpisodeOutcome::Demonstration,
        ] {
            assert_eq!(
                serde_json::from_str::<ApproveRequest>(r#"{"approval_id":2.0}"#).ok(),
                Some(ApproveRequest { approval_id: 2 })
            );
            for bad in [
                r#"{"approval_id":2.5}"#,
                r#"{"approval_id":-1}"#,
                r#"{"approval_id":"2"}"#,
            ] {
                assert!(
                    serde_json::from_str::<ApproveRequest>(bad).is_err(),
                    "{bad}"
                );
            }
            round_trip(&EpisodeList {
                episodes: vec![EpisodeSummary {
                    id: "recordings/4".to_owned(),
                    dataset: "recordings".to_owned(),
                    index: 4,
                    rollout_id: Some("r-000002".to_owned()),
                    policy: Some("expert".to_owned()),
                    frames: 900,
                    fps: 30.0,
                    duration_s: 30.0,
                    started_at_ms: Some(10),
                    outcome,
                    has_predictions: true,
                    flag: Some(EpisodeFlag {
                        reason: FlagReason::Exclude,
                        note: "the grasp slipped twice".to_owned(),
                        by: "alice".to_owned(),
                        at_ms: 12,
                    }),
                }],
                recording: Some(OpenRecording {
                    dataset: "recordings".to_owned(),
                    index: 5,
                    frames: 120,
                    rollout_id: Some("r-000003".to_owned()),
                }),
                records_rollouts: true,
                datasets: vec!["recordings".to_owned(), "examples".to_owned()],
            });
        }
        round_trip(&ApiError {
            code: ErrorCode::NotFound,
            message: "no roll-out r-9".to_owned(),
        });
    }

    #[test]
    fn a_flag_needs_a_short_printable_note_and_a_known_reason() {
        let request = |note: &str| FlagRequest {
            reason: FlagReason::Relabel,
            note: note.to_owned(),
        };
        assert_eq!(
            request("  labels late at the grasp \n").checked_note(),
            Ok("labels late at the grasp".to_owned())
        );
        assert!(request("   ").checked_note().is_err());
        assert!(
            request(&"x".repeat(MAX_FLAG_NOTE_CHARS + 1))
                .checked_note()
                .is_err()
        );
        assert!(
            request(&"é".repeat(MAX_FLAG_NOTE_CHARS))
                .checked_note()
                .is_ok()
        );
        assert!(request("bell \u{7}").checked_note().is_err());
        assert!(serde_json::from_str::<FlagRequest>(r#"{"reason":"delete","note":"x"}"#).is_err());
        for reason in FlagReason::ALL {
            let text = serde_json::to_string(&reason).unwrap();
            assert_eq!(text, format!("\"{}\"", reason.key()));
        }
    }

    #[test]
    fn start_request_defaults_and_strictness() {
        let request: StartRolloutRequest = serde_json::from_str(r#"{"source":"sim"}"#).unwrap();
        assert_eq!(request.policy, None);
        assert!(serde_json::from_str::<StartRolloutRequest>(r#"{"source":"webcam"}"#).is_err());
        assert!(
            serde_json::from_str::<StartRolloutRequest>(r#"{"source":"sim","speed":2}"#).is_err()
        );
    }

    #[test]
    fn terminal_states() {
        assert!(RolloutState::Aborted.is_terminal());
        assert!(RolloutState::Faulted.is_terminal());
        assert!(RolloutState::Completed.is_terminal());
        assert!(!RolloutState::Held.is_terminal());
        assert!(!RolloutState::AwaitingApproval.is_terminal());
    }
}
