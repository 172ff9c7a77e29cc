//! The one error answer of the REST API and the WebSockets' refusals: a status and the shared
//! [`ApiError`] body, from the hub's errors and from malformed JSON alike (STYLE §3).

use axum::Json;
use axum::extract::rejection::JsonRejection;
use axum::extract::{FromRequest, Request};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use surgmoe_runtime::live::CommandError;
use surgmoe_runtime::supervisor::Refusal;
use surgmoe_shared::message::ErrorCode;
use surgmoe_shared::rest::ApiError;

use crate::hub::HubError;

/// An error answer of the REST API: a status and an [`ApiError`] body.
#[derive(Debug)]
pub struct ApiFailure {
    pub status: StatusCode,
    pub body: ApiError,
}

impl ApiFailure {
    pub fn new(status: StatusCode, code: ErrorCode, message: &str) -> ApiFailure {
        ApiFailure {
            status,
            body: ApiError {
                code,
                message: message.to_owned(),
            },
        }
    }
}

impl IntoResponse for ApiFailure {
    fn into_response(self) -> Response {
        if self.status.is_server_error() {
            tracing::error!(status = %self.status, message = %self.body.message, "request failed");
        }
        let mut response = (self.status, Json(self.body)).into_response();
        if self.status == StatusCode::TOO_MANY_REQUESTS {
            response.headers_mut().insert(
                axum::http::header::RETRY_AFTER,
                axum::http::HeaderValue::from(crate::auth::RETRY_AFTER_S),
            );
        }
        response
    }
}

impl From<JsonRejection> for ApiFailure {
    fn from(rejection: JsonRejection) -> Self {
        let status = match &rejection {
            JsonRejection::MissingJsonContentType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            JsonRejection::BytesRejection(_) => StatusCode::PAYLOAD_TOO_LARGE,
            _ => StatusCode::BAD_REQUEST,
        };
        ApiFailure::new(status, ErrorCode::BadMessage, &rejection.body_text())
    }
}

impl From<HubError> for ApiFailure {
    fn from(error: HubError) -> Self {
        let message = error.to_string();
        let (status, code) = match &error {
            HubError::NotFound { .. } => (StatusCode::NOT_FOUND, ErrorCode::NotFound),
            HubError::InvalidRequest(_) => (StatusCode::BAD_REQUEST, ErrorCode::InvalidRequest),
            HubError::InvalidState(_) => (StatusCode::CONFLICT, ErrorCode::InvalidState),
            HubError::Conflict(_) => (StatusCode::CONFLICT, ErrorCode::InvalidRequest),
            HubError::LeaseHeld { .. } => (StatusCode::CONFLICT, ErrorCode::LeaseHeld),
            HubError::AuditUnavailable { .. } => {
                (StatusCode::SERVICE_UNAVAILABLE, ErrorCode::Internal)
            }
            HubError::AbortUnconfirmed { .. } => {
                (StatusCode::SERVICE_UNAVAILABLE, ErrorCode::Internal)
            }
            HubError::Command(CommandError::Busy) => {
                (StatusCode::SERVICE_UNAVAILABLE, ErrorCode::Internal)
            }
            HubError::Command(CommandError::Stopped) => {
                (StatusCode::SERVICE_UNAVAILABLE, ErrorCode::Internal)
            }
            HubError::Command(CommandError::Refused(refusal)) => match refusal {
                Refusal::Forbidden { .. } => (StatusCode::FORBIDDEN, ErrorCode::Forbidden),
                Refusal::InvalidState { .. } | Refusal::StaleHeartbeat { .. } => {
                    (StatusCode::CONFLICT, ErrorCode::InvalidState)
                }
                Refusal::RigUnavailable { .. } => {
                    (StatusCode::SERVICE_UNAVAILABLE, ErrorCode::Internal)
                }
                Refusal::AcknowledgeFailed { .. }
                | Refusal::DeadmanIsTheEnablingDevice
                | Refusal::FaultNotAcknowledged { .. }
                | Refusal::ApprovalMismatch { .. }
                | Refusal::OtherRollout { .. } => (StatusCode::CONFLICT, ErrorCode::InvalidState),
            },
        };
        ApiFailure::new(status, code, &message)
    }
}

/// A JSON body whose rejections are [`ApiFailure`]s (the same error body as every other refusal).
#[derive(Debug)]
pub struct ApiJson<T>(pub T);

impl<T, S> FromRequest<S> for ApiJson<T>
where
    Json<T>: FromRequest<S, Rejection = JsonRejection>,
    S: Send + Sync,
{
    type Rejection = ApiFailure;

    async fn from_request(request: Request, state: &S) -> Result<Self, ApiFailure> {
        Json::<T>::from_request(request, state)
            .await
            .map(|Json(value)| ApiJson(value))
            .map_err(ApiFailure::from)
    }
}
