//! `/api/episodes`: the recorded roll-outs (`--record-dir`) and the datasets the server was
//! given (`--dataset`), for the review page and for other tools: list, one episode's metadata,
//! one frame as JPEG or PNG, the per-frame series as JSON, the episode as a parquet file, and the
//! saliency overlays `surgmoe saliency` wrote for it.
//!
//! Datasets are opened on first use and reopened when their `meta/info.json` changes (the
//! recorder commits an episode); everything that reads files runs on the blocking pool.

use std::path::Path;
use std::sync::Arc;

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path as UrlPath, Query, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use surgmoe_models::saliency::{INDEX_FILE, SaliencyIndex, default_dir as saliency_dir};
use surgmoe_shared::message::{ErrorCode, Role, SupervisorEventNotice};
use surgmoe_shared::rest::{
    ApiError, EpisodeDetail, EpisodeFlag, EpisodeList, EpisodeSaliency, EpisodeSeries,
    EpisodeSummary, FlagRequest, OpenRecording, SaliencyFrameSummary,
};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::audit::AuditKind;
use crate::auth::Caller;
use crate::catalog::{internal, not_found, summary};
use crate::error::{ApiFailure, ApiJson};
use crate::recording::{
    POLICY_CHUNK, POLICY_CHUNK_LEN, POLICY_GRIPPER, POLICY_PHASE_PROBS, SUPERVISOR,
};
use crate::state::AppState;

pub(crate) fn router() -> OpenApiRouter<Arc<AppState>> {
    OpenApiRouter::new()
        .routes(routes!(list))
        .routes(routes!(detail))
        .routes(routes!(frame))
        .routes(routes!(series))
        .routes(routes!(download))
        .routes(routes!(saliency_list))
        .routes(routes!(saliency_image))
        .routes(routes!(flag, unflag))
}

/// A path segment that must be a whole number.
fn number(text: &str, what: &str) -> Result<u64, ApiFailure> {
    text.parse().map_err(|_| {
        ApiFailure::new(
            StatusCode::BAD_REQUEST,
            ErrorCode::InvalidRequest,
            &format!("the {what} must be a whole number, not {text:?}"),
        )
    })
}

async fn blocking<T: Send + 'static>(
    work: impl FnOnce() -> Result<T, ApiFailure> + Send + 'static,
) -> Result<T, ApiFailure> {
    tokio::task::spawn_blocking(work)
        .await
        .map_err(|e| internal(&format!("the reader failed: {e}")))?
}

/// Recorded roll-outs are patient video: a viewer may list them and review their series, but
/// their images (frames, saliency overlays, the download) need an operator or a supervisor. The
/// datasets served beside them with `--dataset` are the server's to share (the operator chose to
/// serve them). Refusals are audited.
fn may_have_images(state: &AppState, caller: &Caller, dataset: &str) -> Result<(), ApiFailure> {
    let recording = state
        .hub()
        .and_then(|hub| hub.recorder())
        .and_then(|recorder| state.episodes().name_of(recorder.dir()))
        .is_some_and(|name| name == dataset);
    if !recording {
        return Ok(());
    }
    crate::access::require(
        state,
        caller,
        &[Role::Operator, Role::Supervisor],
        "have the images of a recorded roll-out (patient video)",
    )
}

/// Every episode of every dataset the server serves, the recording first; the episode being
/// recorded now; and what the server serves (so an empty list can say why).
#[utoipa::path(get, path = "/episodes", tag = "episodes", security(("bearer" = [])),
    responses(
        (status = 200, description = "the episodes", body = EpisodeList),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 500, description = "a dataset cannot be read", body = ApiError),
    ))]
async fn list(
    State(state): State<Arc<AppState>>,
    _caller: Caller,
) -> Result<Json<EpisodeList>, ApiFailure> {
    let recorder = state.hub().and_then(|hub| hub.recorder().map(|r| (hub, r)));
    let recording = recorder.and_then(|(hub, recorder)| {
        let status = recorder.status();
        status.active.then(|| OpenRecording {
            dataset: state
                .episodes()
                .name_of(recorder.dir())
                .unwrap_or("recordings")
                .to_owned(),
            index: status.episode_index.unwrap_or(status.episodes),
            frames: status.frames,
            rollout_id: hub.current_rollout_id(),
        })
    });
    let records_rollouts = recorder.is_some();
    let datasets = state.episodes().names();
    let episodes = blocking(move || {
        let mut episodes = state.episodes().summaries()?;
        with_flags(&state, &mut episodes)?;
        Ok(episodes)
    })
    .await?;
    Ok(Json(EpisodeList {
        episodes,
        recording,
        records_rollouts,
        datasets,
    }))
}

/// One episode: its summary, image size and format, features and the supervisor's events.
#[utoipa::path(get, path = "/episodes/{dataset}/{index}", tag = "episodes",
    security(("bearer" = [])),
    params(("dataset" = String, Path, description = "the dataset's name"),
           ("index" = u64, Path, description = "the episode's index in it")),
    responses(
        (status = 200, description = "the episode", body = EpisodeDetail),
        (status = 400, description = "a malformed index", body = ApiError),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 404, description = "no such dataset or episode", body = ApiError),
        (status = 500, description = "the dataset cannot be read", body = ApiError),
    ))]
async fn detail(
    State(state): State<Arc<AppState>>,
    _caller: Caller,
    UrlPath((name, index)): UrlPath<(String, String)>,
) -> Result<Json<EpisodeDetail>, ApiFailure> {
    let index = number(&index, "episode index")?;
    blocking(move || {
        let catalog = state.episodes();
        let (dataset, index, dir) = catalog.episode_in(&name, index)?;
        let (mut summary, notes) = summary(&name, dir, &dataset, index);
        with_flags(&state, std::slice::from_mut(&mut summary))?;
        let (height, width) = dataset.image_size().unwrap_or((0, 0));
        let first = dataset.episodes[index].0;
        let (left, _) = dataset
            .image_bytes(first)
            .map_err(|e| internal(&e.to_string()))?;
        let notes = notes.unwrap_or_default();
        Ok(Json(EpisodeDetail {
            summary,
            width: width as u32,
            height: height as u32,
            image_format: image_format(&left).to_owned(),
            features: dataset.info.features.keys().cloned().collect(),
            end_reason: notes.end_reason,
            events: notes
                .events
                .into_iter()
                .filter_map(|e| serde_json::from_value::<SupervisorEventNotice>(e).ok())
                .collect(),
            frames_dropped: notes.frames_dropped,
        }))
    })
    .await
}

fn image_format(bytes: &[u8]) -> &'static str {
    if bytes.starts_with(&[0xFF, 0xD8]) {
        "jpeg"
    } else {
        "png"
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
enum Eye {
    Left,
    Right,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
enum ImageKind {
    Jpeg,
    Png,
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct FrameQuery {
    /// `left` (default) or `right`.
    eye: Option<Eye>,
    /// `jpeg` or `png`; default: as stored.
    format: Option<ImageKind>,
}

/// One eye of one frame, as JPEG or PNG.
#[utoipa::path(get, path = "/episodes/{dataset}/{index}/frames/{frame}", tag = "episodes",
    security(("bearer" = [])),
    params(("dataset" = String, Path, description = "the dataset's name"),
           ("index" = u64, Path, description = "the episode's index in it"),
           ("frame" = u64, Path, description = "the frame's index in the episode"),
           FrameQuery),
    responses(
        (status = 200, description = "the image",
            content((Vec<u8> = "image/jpeg"), (Vec<u8> = "image/png"))),
        (status = 400, description = "a bad eye or format", body = ApiError),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 404, description = "no such dataset, episode or frame", body = ApiError),
        (status = 500, description = "the dataset cannot be read", body = ApiError),
    ))]
async fn frame(
    State(state): State<Arc<AppState>>,
    caller: Caller,
    UrlPath((name, index, frame)): UrlPath<(String, String, String)>,
    query: Result<Query<FrameQuery>, QueryRejection>,
) -> Result<Response, ApiFailure> {
    may_have_images(&state, &caller, &name)?;
    let bad = |message: &str| {
        ApiFailure::new(StatusCode::BAD_REQUEST, ErrorCode::InvalidRequest, message)
    };
    let index = number(&index, "episode index")?;
    let frame = number(&frame, "frame index")?;
    let Query(query) = query.map_err(|e| {
        bad(&format!(
            "{} (eye: left or right; format: jpeg or png)",
            e.body_text()
        ))
    })?;
    let right = query.eye == Some(Eye::Right);
    let wanted = query.format.map(|f| match f {
        ImageKind::Jpeg => "jpeg",
        ImageKind::Png => "png",
    });
    let (bytes, format) = blocking(move || {
        let (dataset, index) = state.episodes().episode(&name, index)?;
        let (from, to) = dataset.episodes[index];
        let at = usize::try_from(frame)
            .ok()
            .filter(|f| *f < to - from)
            .ok_or_else(|| {
                not_found(&format!(
                    "episode {index} has {} frames; there is no frame {frame}",
                    to - from
                ))
            })?;
        let (left, right_bytes) = dataset
            .image_bytes(from + at)
            .map_err(|e| internal(&e.to_string()))?;
        let stored = if right { right_bytes } else { left };
        let have = image_format(&stored);
        match wanted {
            None => Ok((stored, have)),
            Some(w) if w == have => Ok((stored, have)),
            Some(w) => {
                let image = image::load_from_memory(&stored)
                    .map_err(|e| internal(&format!("frame {frame}: {e}")))?
                    .to_rgb8();
                let mut out = std::io::Cursor::new(Vec::new());
                let (format, name) = if w == "png" {
                    (image::ImageFormat::Png, "png")
                } else {
                    (image::ImageFormat::Jpeg, "jpeg")
                };
                image
                    .write_to(&mut out, format)
                    .map_err(|e| internal(&format!("frame {frame}: {e}")))?;
                Ok((out.into_inner(), name))
            }
        }
    })
    .await?;
    let content_type = if format == "jpeg" {
        "image/jpeg"
    } else {
        "image/png"
    };
    Ok(([(header::CONTENT_TYPE, content_type)], bytes).into_response())
}

/// Per-frame tip, gripper, action, labelled phase and (recordings) the policy's predictions.
#[utoipa::path(get, path = "/episodes/{dataset}/{index}/series", tag = "episodes",
    security(("bearer" = [])),
    params(("dataset" = String, Path, description = "the dataset's name"),
           ("index" = u64, Path, description = "the episode's index in it")),
    responses(
        (status = 200, description = "the series", body = EpisodeSeries),
        (status = 400, description = "a malformed index", body = ApiError),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 404, description = "no such dataset or episode", body = ApiError),
        (status = 500, description = "the dataset cannot be read", body = ApiError),
    ))]
async fn series(
    State(state): State<Arc<AppState>>,
    _caller: Caller,
    UrlPath((name, index)): UrlPath<(String, String)>,
) -> Result<Json<EpisodeSeries>, ApiFailure> {
    let index = number(&index, "episode index")?;
    blocking(move || {
        let (dataset, index, dir) = state.episodes().episode_in(&name, index)?;
        let left_eye = crate::catalog::read_notes(dir, index).and_then(|n| n.left_eye);
        let (from, to) = dataset.episodes[index];
        let fps = f64::from(dataset.info.fps.max(1));
        let extra = |feature: &str| {
            dataset
                .extra(index, feature)
                .map_err(|e| internal(&e.to_string()))
        };
        let phase_probs = extra(POLICY_PHASE_PROBS)?.map(|rows| {
            rows.iter()
                .map(|r| std::array::from_fn(|i| r.get(i).copied().unwrap_or(0.0)))
                .collect()
        });
        let gripper = extra(POLICY_GRIPPER)?.map(|rows| {
            rows.iter()
                .map(|r| r.first().copied().unwrap_or(0.0))
                .collect()
        });
        let events = extra(SUPERVISOR)?.map(|rows| {
            rows.iter()
                .map(|r| r.get(1).copied().unwrap_or(0.0).max(0.0) as u32)
                .collect()
        });
        let path = match (left_eye, extra(POLICY_CHUNK)?, extra(POLICY_CHUNK_LEN)?) {
            (Some(eye), Some(chunks), Some(lens)) => Some(
                dataset.states[from..to]
                    .iter()
                    .zip(chunks.iter().zip(&lens))
                    .map(|(state, (chunk, len))| {
                        predicted_path(eye, [state[0], state[1], state[2]], chunk, len)
                    })
                    .collect(),
            ),
            _ => None,
        };
        Ok(Json(EpisodeSeries {
            fps,
            timestamp_s: (0..to - from).map(|t| (t as f64 / fps) as f32).collect(),
            tip_m: dataset.states[from..to]
                .iter()
                .map(|s| [s[0], s[1], s[2]])
                .collect(),
            gripper_closed: dataset.states[from..to]
                .iter()
                .map(|s| s[3] > 0.5)
                .collect(),
            action: dataset.actions[from..to].to_vec(),
            phase: dataset.phases[from..to].to_vec(),
            predicted_phase_probs: phase_probs,
            predicted_gripper_prob: gripper,
            supervisor_events: events,
            predicted_path_left: path,
        }))
    })
    .await
}

/// The episode's saliency index; `Ok(None)` when `surgmoe saliency` has not run for it.
fn read_saliency(dir: &Path, index: usize) -> Result<Option<SaliencyIndex>, ApiFailure> {
    let path = saliency_dir(dir, index).join(INDEX_FILE);
    let bytes = match std::fs::read(&path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(internal(&format!("{}: {e}", path.display()))),
    };
    serde_json::from_slice(&bytes)
        .map(Some)
        .map_err(|e| internal(&format!("{} is not a saliency index: {e}", path.display())))
}

/// The AblationCAM overlays made for the episode (`surgmoe saliency`); an empty list when none.
#[utoipa::path(get, path = "/episodes/{dataset}/{index}/saliency", tag = "episodes",
    security(("bearer" = [])),
    params(("dataset" = String, Path, description = "the dataset's name"),
           ("index" = u64, Path, description = "the episode's index in it")),
    responses(
        (status = 200, description = "the overlays' frames", body = EpisodeSaliency),
        (status = 400, description = "a malformed index", body = ApiError),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 404, description = "no such dataset or episode", body = ApiError),
        (status = 500, description = "the saliency index cannot be read", body = ApiError),
    ))]
async fn saliency_list(
    State(state): State<Arc<AppState>>,
    _caller: Caller,
    UrlPath((name, index)): UrlPath<(String, String)>,
) -> Result<Json<EpisodeSaliency>, ApiFailure> {
    let index = number(&index, "episode index")?;
    blocking(move || {
        let catalog = state.episodes();
        let (_, index, dir) = catalog.episode_in(&name, index)?;
        let Some(found) = read_saliency(dir, index)? else {
            return Ok(Json(EpisodeSaliency::default()));
        };
        Ok(Json(EpisodeSaliency {
            checkpoint: Some(found.checkpoint),
            frames: found
                .frames
                .into_iter()
                .map(|f| SaliencyFrameSummary {
                    frame: f.frame as u64,
                    label_phase: f.label_phase,
                    gate_phase: f.gate_phase,
                })
                .collect(),
        }))
    })
    .await
}

/// One frame's AblationCAM overlay (both eyes side by side), PNG.
#[utoipa::path(get, path = "/episodes/{dataset}/{index}/saliency/{frame}", tag = "episodes",
    security(("bearer" = [])),
    params(("dataset" = String, Path, description = "the dataset's name"),
           ("index" = u64, Path, description = "the episode's index in it"),
           ("frame" = u64, Path, description = "a frame listed by the saliency index")),
    responses(
        (status = 200, description = "the overlay", content_type = "image/png"),
        (status = 400, description = "a malformed index or frame", body = ApiError),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 404, description = "no such dataset, episode or overlay", body = ApiError),
        (status = 500, description = "the saliency files cannot be read", body = ApiError),
    ))]
async fn saliency_image(
    State(state): State<Arc<AppState>>,
    caller: Caller,
    UrlPath((name, index, frame)): UrlPath<(String, String, String)>,
) -> Result<Response, ApiFailure> {
    may_have_images(&state, &caller, &name)?;
    let index = number(&index, "episode index")?;
    let frame = number(&frame, "frame index")?;
    let bytes = blocking(move || {
        let catalog = state.episodes();
        let (_, index, dir) = catalog.episode_in(&name, index)?;
        let found = read_saliency(dir, index)?
            .ok_or_else(|| not_found(&format!("episode {index} has no saliency overlays")))?;
        let entry = found
            .frames
            .iter()
            .find(|f| f.frame as u64 == frame)
            .ok_or_else(|| {
                not_found(&format!("episode {index} has no overlay of frame {frame}"))
            })?;
        // The index names a file beside it, never a path elsewhere.
        let plain = Path::new(&entry.image)
            .file_name()
            .is_some_and(|n| n == entry.image.as_str());
        if !plain || !entry.image.ends_with(".png") {
            return Err(internal(&format!(
                "the saliency index names {:?}, not a PNG beside it",
                entry.image
            )));
        }
        let path = saliency_dir(dir, index).join(&entry.image);
        std::fs::read(&path).map_err(|e| internal(&format!("{}: {e}", path.display())))
    })
    .await?;
    Ok(([(header::CONTENT_TYPE, "image/png")], bytes).into_response())
}

/// The episode's rows, every column, as one parquet file (the data file's schema).
#[utoipa::path(get, path = "/episodes/{dataset}/{index}/download", tag = "episodes",
    security(("bearer" = [])),
    params(("dataset" = String, Path, description = "the dataset's name"),
           ("index" = u64, Path, description = "the episode's index in it")),
    responses(
        (status = 200, description = "the episode", content_type = "application/vnd.apache.parquet"),
        (status = 400, description = "a malformed index", body = ApiError),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 404, description = "no such dataset or episode", body = ApiError),
        (status = 500, description = "the dataset cannot be read", body = ApiError),
    ))]
async fn download(
    State(state): State<Arc<AppState>>,
    caller: Caller,
    UrlPath((name, index)): UrlPath<(String, String)>,
) -> Result<Response, ApiFailure> {
    may_have_images(&state, &caller, &name)?;
    let index = number(&index, "episode index")?;
    let (bytes, file_name) = blocking(move || {
        let (dataset, index) = state.episodes().episode(&name, index)?;
        let bytes = dataset
            .write_episode(index, Vec::new())
            .map_err(|e| internal(&e.to_string()))?;
        Ok((bytes, format!("{name}-episode-{index:06}.parquet")))
    })
    .await?;
    Ok((
        [
            (
                header::CONTENT_TYPE,
                "application/vnd.apache.parquet".to_owned(),
            ),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{file_name}\""),
            ),
        ],
        bytes,
    )
        .into_response())
}

/// A recorded chunk (`policy.chunk`, `steps` of them in use) as the tip path it predicts from
/// `tip`, over the left image: what the live console drew at that frame.
fn predicted_path(
    eye: surgmoe_runtime::rig::LeftEye,
    tip: [f32; 3],
    chunk: &[f32],
    steps: &[f32],
) -> Vec<Option<[f32; 2]>> {
    let steps = steps
        .first()
        .filter(|s| s.is_finite() && **s >= 0.0)
        .map_or(0, |s| *s as usize)
        .min(chunk.len() / 3);
    let mut at = tip.map(f64::from);
    (0..steps)
        .map(|j| {
            for (axis, delta) in at.iter_mut().zip(&chunk[3 * j..3 * j + 3]) {
                *axis += f64::from(*delta);
            }
            eye.project(at)
        })
        .collect()
}

/// Puts each summary's flag on it (a server without `--data-dir` keeps none).
fn with_flags(state: &AppState, summaries: &mut [EpisodeSummary]) -> Result<(), ApiFailure> {
    let Ok(flags) = state.flags() else {
        return Ok(());
    };
    let (all, unreadable) = flags.all().map_err(|e| internal(&e.to_string()))?;
    for e in unreadable {
        tracing::warn!("a flag in review.sqlite cannot be read: {e}");
    }
    for summary in summaries {
        summary.flag = all.get(&(summary.dataset.clone(), summary.index)).cloned();
    }
    Ok(())
}

fn wall_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
}

/// Flags an episode for re-labelling or exclusion from training, with a note; replaces its
/// flag if it had one. Operators and supervisors only; audited (`episode_flagged`).
#[utoipa::path(put, path = "/episodes/{dataset}/{index}/flag", tag = "episodes",
    security(("bearer" = [])),
    params(("dataset" = String, Path, description = "the dataset's name"),
           ("index" = u64, Path, description = "the episode's index in it")),
    request_body = FlagRequest,
    responses(
        (status = 200, description = "the flag as kept", body = EpisodeFlag),
        (status = 400, description = "a malformed index, reason or note", body = ApiError),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 403, description = "a viewer", body = ApiError),
        (status = 404, description = "no such dataset or episode", body = ApiError),
        (status = 415, description = "the body is not JSON", body = ApiError),
        (status = 503, description = "the server keeps no flags (no `--data-dir`)", body = ApiError),
    ))]
async fn flag(
    State(state): State<Arc<AppState>>,
    caller: Caller,
    UrlPath((name, index)): UrlPath<(String, String)>,
    body: Result<ApiJson<FlagRequest>, ApiFailure>,
) -> Result<Json<EpisodeFlag>, ApiFailure> {
    crate::access::require(
        &state,
        &caller,
        &[Role::Operator, Role::Supervisor],
        "flag an episode",
    )?;
    let index = number(&index, "episode index")?;
    let ApiJson(request) = body?;
    blocking(move || {
        // Which episode first: a note is judged only for one that exists.
        state.episodes().episode(&name, index)?;
        let note = request.checked_note().map_err(|message| {
            ApiFailure::new(StatusCode::BAD_REQUEST, ErrorCode::InvalidRequest, &message)
        })?;
        let flag = EpisodeFlag {
            reason: request.reason,
            note,
            by: caller.user.clone(),
            at_ms: wall_ms(),
        };
        let previous = state
            .flags()?
            .set(&name, index, &flag)
            .map_err(|e| internal(&e.to_string()))?;
        state.audit().note(
            AuditKind::Action,
            "episode_flagged",
            None,
            Some(&caller.user),
            Some(caller.role),
            &format!(
                "{name}/{index} flagged to {}: {}{}",
                flag.reason.describe(),
                flag.note,
                previous.map_or(String::new(), |p| format!(
                    " (replacing {}'s flag to {}: {})",
                    p.by,
                    p.reason.describe(),
                    p.note
                ))
            ),
        );
        Ok(Json(flag))
    })
    .await
}

/// Clears an episode's flag. Operators and supervisors only; audited (`episode_unflagged`).
#[utoipa::path(delete, path = "/episodes/{dataset}/{index}/flag", tag = "episodes",
    security(("bearer" = [])),
    params(("dataset" = String, Path, description = "the dataset's name"),
           ("index" = u64, Path, description = "the episode's index in it")),
    responses(
        (status = 200, description = "the flag that was cleared", body = EpisodeFlag),
        (status = 400, description = "a malformed index", body = ApiError),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 403, description = "a viewer", body = ApiError),
        (status = 404, description = "no such episode, or it has no flag", body = ApiError),
        (status = 503, description = "the server keeps no flags (no `--data-dir`)", body = ApiError),
    ))]
async fn unflag(
    State(state): State<Arc<AppState>>,
    caller: Caller,
    UrlPath((name, index)): UrlPath<(String, String)>,
) -> Result<Json<EpisodeFlag>, ApiFailure> {
    crate::access::require(
        &state,
        &caller,
        &[Role::Operator, Role::Supervisor],
        "clear an episode's flag",
    )?;
    let index = number(&index, "episode index")?;
    blocking(move || {
        state.episodes().episode(&name, index)?;
        let cleared = state
            .flags()?
            .clear(&name, index)
            .map_err(|e| internal(&e.to_string()))?
            .ok_or_else(|| not_found(&format!("{name}/{index} has no flag")))?;
        state.audit().note(
            AuditKind::Action,
            "episode_unflagged",
            None,
            Some(&caller.user),
            Some(caller.role),
            &format!(
                "{name}/{index}: cleared {}'s flag to {}: {}",
                cleared.by,
                cleared.reason.describe(),
                cleared.note
            ),
        );
        Ok(Json(cleared))
    })
    .await
}

#[cfg(test)]
mod tests {
    use super::*;
    use surgmoe_runtime::rig::LeftEye;

    #[test]
    fn a_recorded_chunk_is_drawn_from_the_tip_and_stops_at_its_length() {
        let eye = LeftEye {
            hfov_rad: 1.0,
            baseline_m: 0.0,
            aspect: 1.0,
        };
        // Straight ahead, then 1 cm right twice; the third step is past the chunk's length.
        let chunk = [0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.01, 0.0, 0.0, 9.0, 9.0, 9.0];
        let path = predicted_path(eye, [0.0, 0.0, 0.1], &chunk, &[3.0]);
        assert_eq!(path.len(), 3);
        assert_eq!(path[0], Some([0.5, 0.5]));
        let (u1, u2) = (path[1].unwrap()[0], path[2].unwrap()[0]);
        assert!(u1 > 0.5 && u2 > u1, "{path:?}");
        // A length past the columns, a negative or NaN one, and a step behind the eye.
        assert_eq!(
            predicted_path(eye, [0.0, 0.0, 0.1], &chunk, &[99.0]).len(),
            4
        );
        assert!(predicted_path(eye, [0.0, 0.0, 0.1], &chunk, &[-1.0]).is_empty());
        assert!(predicted_path(eye, [0.0, 0.0, 0.1], &chunk, &[f32::NAN]).is_empty());
        assert_eq!(
            predicted_path(eye, [0.0, 0.0, 0.1], &[0.0, 0.0, -0.2], &[1.0]),
            vec![None]
        );
    }
}
