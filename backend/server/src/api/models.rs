//! `/api/models`: which policy the live loop runs, and the checkpoints the server could run
//! (the directories under `--models-dir` that hold a `config.json` and a `model.safetensors`).

use std::path::Path;
use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use surgmoe_shared::rest::{ApiError, ModelInfo, ModelList};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::auth::Caller;
use crate::error::ApiFailure;
use crate::state::AppState;

pub(crate) fn router() -> OpenApiRouter<Arc<AppState>> {
    OpenApiRouter::new()
        .routes(routes!(list))
        .routes(routes!(phasenet))
}

/// Where the review page's PhaseNet lives: `<models dir>/phasenet/`.
pub const PHASENET_DIR: &str = "phasenet";

/// The files of a PhaseNet, as the path names them (for the document; the handler checks).
#[derive(Debug, Clone, Copy, serde::Serialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
enum PhaseNetFile {
    Config,
    Weights,
}

/// A file of the review page's PhaseNet (`config`: phasenet.json, `weights`:
/// phasenet.safetensors), from `<models dir>/phasenet/` (`surgmoe phasenet train --out` writes
/// both). The browser runs it; the server only hands out the bytes.
#[utoipa::path(get, path = "/models/phasenet/{file}", tag = "server", security(("bearer" = [])),
    params(("file" = inline(PhaseNetFile), Path, description = "`config` or `weights`")),
    responses(
        (status = 200, description = "the file", content_type = "application/octet-stream"),
        (status = 400, description = "neither config nor weights", body = ApiError),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 404, description = "no PhaseNet in the models directory", body = ApiError),
    ))]
async fn phasenet(
    State(state): State<Arc<AppState>>,
    _caller: Caller,
    axum::extract::Path(file): axum::extract::Path<String>,
) -> Result<axum::response::Response, ApiFailure> {
    use axum::http::{StatusCode, header};
    use axum::response::IntoResponse as _;
    use surgmoe_shared::message::ErrorCode;
    let file = match file.as_str() {
        "config" => PhaseNetFile::Config,
        "weights" => PhaseNetFile::Weights,
        _ => {
            return Err(ApiFailure::new(
                StatusCode::BAD_REQUEST,
                ErrorCode::InvalidRequest,
                "the file is `config` or `weights`",
            ));
        }
    };
    let name = match file {
        PhaseNetFile::Config => surgmoe_models::train::PHASENET_CONFIG,
        PhaseNetFile::Weights => surgmoe_models::train::PHASENET_WEIGHTS,
    };
    let missing = || {
        ApiFailure::new(
            StatusCode::NOT_FOUND,
            ErrorCode::NotFound,
            "no PhaseNet in the models directory (surgmoe phasenet train --out <models dir>/phasenet)",
        )
    };
    let path = state
        .models_dir()
        .ok_or_else(missing)?
        .join(PHASENET_DIR)
        .join(name);
    let bytes = tokio::fs::read(&path).await.map_err(|_| missing())?;
    Ok(([(header::CONTENT_TYPE, "application/octet-stream")], bytes).into_response())
}

/// The checkpoints directly under `dir`, by name; unreadable entries are skipped.
pub fn scan(dir: &Path) -> Vec<ModelInfo> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut models: Vec<ModelInfo> = entries
        .filter_map(Result::ok)
        .map(|entry| entry.path())
        .flat_map(|path| [path.join("pretrained_model"), path])
        .filter(|path| surgmoe_runtime::policy::checkpoint_exists(path))
        .filter_map(|path| {
            let config = surgmoe_models::checkpoint::read_config(&path).ok()?;
            let name = path
                .components()
                .rev()
                .map(|c| c.as_os_str().to_string_lossy().into_owned())
                .find(|c| c != "pretrained_model")?;
            Some(ModelInfo {
                name,
                kind: config.variant.name().to_owned(),
                path: Some(path.display().to_string()),
            })
        })
        .collect();
    models.sort_by(|a, b| a.name.cmp(&b.name));
    models
}

/// The loaded policy and the available checkpoints.
#[utoipa::path(get, path = "/models", tag = "server", security(("bearer" = [])),
    responses(
        (status = 200, description = "the models", body = ModelList),
        (status = 401, description = "no valid token", body = ApiError),
    ))]
async fn list(
    State(state): State<Arc<AppState>>,
    _caller: Caller,
) -> Result<Json<ModelList>, ApiFailure> {
    let loaded = state.hub().map(|hub| {
        let setup = hub.setup();
        ModelInfo {
            name: setup.policy.clone(),
            kind: setup.policy_kind.clone(),
            path: setup.policy_path.clone(),
        }
    });
    let available = match state.models_dir() {
        Some(dir) => {
            let dir = dir.to_owned();
            tokio::task::spawn_blocking(move || scan(&dir))
                .await
                .unwrap_or_default()
        }
        None => Vec::new(),
    };
    Ok(Json(ModelList { loaded, available }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use surgmoe_models::act::ActModel;
    use surgmoe_models::checkpoint::{ActionStats, save};
    use surgmoe_models::config::{ModelConfig, Preset, Variant};

    #[test]
    fn checkpoints_are_found_by_name_and_kind_and_other_entries_skipped() {
        let dir = tempfile::tempdir().unwrap();
        for (name, variant, nested) in [
            ("moe", Variant::MoeAct, true),
            ("baseline", Variant::Act, false),
        ] {
            let config = ModelConfig::preset(Preset::Tiny, variant);
            let (_, store) = ActModel::init(&config, 0, &candle_core::Device::Cpu).unwrap();
            let mut out = dir.path().join(name);
            if nested {
                out = out.join("pretrained_model");
            }
            save(
                &out,
                &config,
                &store,
                &ActionStats::zero_mean(config.action_dim, 0.001),
            )
            .unwrap();
        }
        std::fs::create_dir(dir.path().join("empty")).unwrap();
        std::fs::write(dir.path().join("notes.txt"), "not a checkpoint").unwrap();
        let found = scan(dir.path());
        let names: Vec<(&str, &str)> = found
            .iter()
            .map(|m| (m.name.as_str(), m.kind.as_str()))
            .collect();
        assert_eq!(names, [("baseline", "act"), ("moe", "moe_act")]);
        assert!(scan(Path::new("/nonexistent")).is_empty());
    }
}
