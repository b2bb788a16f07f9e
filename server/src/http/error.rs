//! API errors: every failure becomes a JSON body `{"error": CODE, "message": TEXT, "status": N}`
//! with the matching HTTP status (4xx for anything the client sent, 503 when overloaded).
//!
//! [`json_errors`] gives the same body to the error responses that axum and tower-http build
//! themselves (404 from the static files, 405 from method routing, extractor rejections), and
//! [`echo`] caps what a message repeats of the client's input.

use axum::extract::Request;
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use thiserror::Error;
use utoipa::ToSchema;

/// An error answered to the client.
#[derive(Debug, Error)]
#[error("{message}")]
pub struct ApiError {
    /// HTTP status.
    pub status: StatusCode,
    /// Stable machine-readable code (`missing_field`, `bad_image`, ...).
    pub code: &'static str,
    /// Human-readable explanation.
    pub message: String,
    /// Seconds for `Retry-After` (503 only).
    pub retry_after: Option<u32>,
}

/// The JSON body of every error response.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    /// Stable code, e.g. `bad_image`, `missing_field`, `too_large`, `overloaded`.
    pub error: String,
    /// What went wrong and how to fix it.
    pub message: String,
    /// The HTTP status, repeated.
    pub status: u16,
}

impl ApiError {
    /// A new error.
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        Self {
            status,
            code,
            message: message.into(),
            retry_after: None,
        }
    }
    /// 400: malformed request.
    pub fn bad_request(code: &'static str, message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, code, message)
    }
    /// 413: body or image too large.
    pub fn too_large(code: &'static str, message: impl Into<String>) -> Self {
        Self::new(StatusCode::PAYLOAD_TOO_LARGE, code, message)
    }
    /// 415: not multipart, or an image format other than JPEG/PNG.
    pub fn unsupported(code: &'static str, message: impl Into<String>) -> Self {
        Self::new(StatusCode::UNSUPPORTED_MEDIA_TYPE, code, message)
    }
    /// 422: well-formed request whose content cannot be used.
    pub fn unprocessable(code: &'static str, message: impl Into<String>) -> Self {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, code, message)
    }
    /// 503 with `Retry-After`.
    pub fn overloaded(message: impl Into<String>, retry_after: u32) -> Self {
        Self {
            retry_after: Some(retry_after),
            ..Self::new(StatusCode::SERVICE_UNAVAILABLE, "overloaded", message)
        }
    }
    /// 500: a bug or a model failure (never caused by input alone).
    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", message)
    }
    /// The body.
    pub fn body(&self) -> ErrorBody {
        ErrorBody {
            error: self.code.to_string(),
            message: self.message.clone(),
            status: self.status.as_u16(),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut resp = (self.status, axum::Json(self.body())).into_response();
        if let Some(s) = self.retry_after {
            resp.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        resp
    }
}

/// Characters of client input a message repeats before it is cut.
pub const ECHO_CHARS: usize = 64;

/// `s` as a message may quote it: at most [`ECHO_CHARS`] characters, then `…(N bytes)` with
/// the full length; control characters become `?` (so nothing a client sends can forge log
/// lines or flood a response).
pub fn echo(s: &str) -> String {
    let mut out: String = s
        .chars()
        .take(ECHO_CHARS)
        .map(|c| if c.is_control() { '?' } else { c })
        .collect();
    if s.chars().nth(ECHO_CHARS).is_some() {
        out.push_str(&format!("…({} bytes)", s.len()));
    }
    out
}

/// Largest non-JSON error body that [`json_errors`] reads to quote in its message.
const MAX_WRAPPED_BODY: usize = 4096;

/// The code of an error response that did not come from an [`ApiError`].
fn code_for(status: StatusCode) -> &'static str {
    match status.as_u16() {
        400 => "bad_request",
        404 => "not_found",
        405 => "method_not_allowed",
        408 => "request_timeout",
        411 => "length_required",
        413 => "too_large",
        414 => "uri_too_long",
        415 => "unsupported_media_type",
        416 => "range_not_satisfiable",
        422 => "unprocessable",
        431 => "headers_too_large",
        503 => "unavailable",
        s if s >= 500 => "internal",
        _ => "error",
    }
}

/// Response middleware: an error status (4xx, 5xx) whose body is not JSON gets the
/// [`ErrorBody`] shape. The message says what was asked (`GET /nope`, quoted with [`echo`]) and,
/// for 405, which methods the route takes; a plain-text body (an axum rejection) becomes the
/// message. Headers such as `Allow` and `Retry-After` are kept.
pub async fn json_errors(req: Request, next: Next) -> Response {
    let (method, path) = (req.method().clone(), req.uri().path().to_string());
    let resp = next.run(req).await;
    let status = resp.status();
    if !(status.is_client_error() || status.is_server_error()) {
        return resp;
    }
    let is_json = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    if is_json {
        return resp;
    }
    let (mut parts, body) = resp.into_parts();
    let text = axum::body::to_bytes(body, MAX_WRAPPED_BODY)
        .await
        .map(|b| String::from_utf8_lossy(&b).trim().to_string())
        .unwrap_or_default();
    let what = format!("{method} {}", echo(&path));
    let message = match status {
        StatusCode::NOT_FOUND => format!("{what}: no such endpoint or file"),
        StatusCode::METHOD_NOT_ALLOWED => {
            let allow = parts
                .headers
                .get(header::ALLOW)
                .and_then(|v| v.to_str().ok())
                .unwrap_or("")
                .to_string();
            if allow.is_empty() {
                format!("{what}: method not allowed")
            } else {
                format!("{what}: method not allowed; this path takes {allow}")
            }
        }
        _ if !text.is_empty() => format!("{what}: {}", echo(&text)),
        _ => format!(
            "{what}: {}",
            status.canonical_reason().unwrap_or("error").to_lowercase()
        ),
    };
    let body = ErrorBody {
        error: code_for(status).to_string(),
        message,
        status: status.as_u16(),
    };
    let json = serde_json::to_vec(&body).unwrap_or_default();
    parts.headers.remove(header::CONTENT_LENGTH);
    parts.headers.remove(header::CONTENT_ENCODING);
    parts
        .headers
        .insert(header::CONTENT_TYPE, HeaderValue::from_static("application/json"));
    Response::from_parts(parts, axum::body::Body::from(json))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn echo_caps_long_input_and_hides_control_characters() {
        assert_eq!(echo("short"), "short");
        let s = "é".repeat(100);
        let e = echo(&s);
        assert_eq!(e.chars().filter(|&c| c == 'é').count(), ECHO_CHARS);
        assert!(e.ends_with("…(200 bytes)"), "{e}");
        assert_eq!(echo("a\r\nb\u{1b}[31m"), "a??b?[31m");
        assert_eq!(echo(&"x".repeat(ECHO_CHARS)), "x".repeat(ECHO_CHARS));
    }
}
