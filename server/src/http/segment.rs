//! `POST /segment`: multipart upload → free-space mask (JSON with base64 PNGs, or the bare
//! mask PNG with `Accept: image/png`).

use std::sync::Arc;
use std::time::Instant;

use axum::extract::multipart::{MultipartError, MultipartRejection};
use axum::extract::{Extension, Multipart, State};
use axum::http::{header, HeaderMap, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::Json;
use base64::Engine as _;
use freespace_core::image::DepthScale;
use freespace_core::pipeline::{Mode, UnknownMode};
use freespace_labeller::policy::Profile;
use serde::Serialize;
use utoipa::ToSchema;

use super::error::{echo, ApiError, ErrorBody};
use super::worker::{no_segmenter, Method, Scores, SegmentJob, Timings};
use super::{AppState, BodyRead, RequestId};

/// Longest value of a text field (`k`, `mode`, ...), bytes: every valid value is a few bytes.
pub const MAX_TEXT_FIELD: usize = 1024;

/// The multipart form of `POST /segment` (documentation only).
#[derive(Debug, ToSchema)]
#[allow(dead_code)]
pub struct SegmentForm {
    /// The photo: JPEG or PNG, at most `--max-pixels` pixels, EXIF orientation honoured.
    #[schema(value_type = String, format = Binary)]
    image: Vec<u8>,
    /// Optional free-space label (PNG, same size): 0 = not free, non-zero = free
    /// (largest of R, G, B), `label_ignore` = not scored. Adds `metrics`.
    #[schema(value_type = Option<String>, format = Binary)]
    label: Option<Vec<u8>>,
    /// Optional sensor depth: 16-bit grayscale PNG in millimetres (0 = no reading), same size.
    #[schema(value_type = Option<String>, format = Binary)]
    depth: Option<Vec<u8>>,
    /// `auto` (default: the unsupervised pipeline) or `model` (the installed segmenter).
    method: Option<Method>,
    /// k-means clusters, 2..=16 (`auto`).
    k: Option<u32>,
    /// Pipeline mode for `auto`: `geometric` (default; alias `default`), `paper`, `tsutsui`. Each
    /// mode uses the models and parameters `freespace label --mode` uses (same masks).
    mode: Option<String>,
    /// Superpixel count, 16..=5000 (`auto`).
    superpixels: Option<u32>,
    /// Speed/accuracy profile for `auto`: `default` (as `freespace label`) or `realtime` (the
    /// ROS 2 node's default; as `freespace label --profile realtime`: same masks).
    profile: Option<String>,
    /// Label value that is not scored (e.g. 255 for "unknown"), 0..=65535.
    label_ignore: Option<u32>,
    /// `false` to leave the depth map out of the JSON (default `true`).
    include_depth: Option<bool>,
}

/// The depth used, for the demo (DASP in the browser).
#[derive(Debug, Serialize, ToSchema)]
pub struct DepthOut {
    /// Width (the working resolution, not necessarily the photo's).
    pub width: usize,
    /// Height.
    pub height: usize,
    /// `metric` (sensor) or `relative` (monocular model).
    pub scale: String,
    /// `mm` (value = millimetres) or `normalised` (1..65535 spans `min..max` linearly).
    pub unit: String,
    /// Smallest valid depth (metres or relative units); 0 in the PNG = no value.
    pub min: f32,
    /// Largest valid depth.
    pub max: f32,
    /// 16-bit grayscale PNG, base64.
    pub png: String,
}

/// The JSON answer of `POST /segment`.
#[derive(Debug, Serialize, ToSchema)]
pub struct SegmentResponse {
    /// Request id (also in `x-request-id`).
    pub request_id: String,
    /// Image width (after EXIF orientation).
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Method that ran.
    pub method: Method,
    /// The free-space mask at the image size: 8-bit grayscale PNG (255 = free), base64.
    pub mask_png: String,
    /// Fraction of pixels labelled free.
    pub free_fraction: f64,
    /// Scores against the label, when one was sent.
    pub metrics: Option<Scores>,
    /// Per-stage timings, ms.
    pub timings_ms: Timings,
    /// Models that ran.
    pub models: Vec<String>,
    /// Fallbacks the pipeline took.
    pub notes: Vec<String>,
    /// Depth used (absent without depth, or with `include_depth=false`).
    pub depth: Option<DepthOut>,
}

fn multipart_error(e: MultipartError) -> ApiError {
    if e.status().as_u16() == 413 {
        ApiError::too_large("body_too_large", format!("request body too large: {}", echo(&e.body_text())))
    } else {
        ApiError::bad_request("bad_multipart", format!("malformed multipart body: {}", echo(&e.body_text())))
    }
}

fn parse<T>(name: &str, v: &str, lo: T, hi: T) -> Result<T, ApiError>
where
    T: std::str::FromStr + PartialOrd + std::fmt::Display + Copy,
{
    match v.trim().parse::<T>() {
        Ok(x) if x >= lo && x <= hi => Ok(x),
        _ => Err(ApiError::unprocessable(
            "bad_field",
            format!("field '{name}' must be a number in {lo}..={hi}, got '{}'", echo(v)),
        )),
    }
}

#[derive(Default)]
struct Form {
    image: Option<Vec<u8>>,
    label: Option<Vec<u8>>,
    depth: Option<Vec<u8>>,
    method: Option<Method>,
    k: Option<usize>,
    mode: Option<Mode>,
    superpixels: Option<usize>,
    profile: Option<Profile>,
    label_ignore: Option<u16>,
    include_depth: Option<bool>,
}

/// A text field's value, read up to [`MAX_TEXT_FIELD`] bytes (a longer one is refused unread).
async fn read_text(name: &str, mut field: axum::extract::multipart::Field<'_>) -> Result<String, ApiError> {
    let mut buf = Vec::new();
    while let Some(chunk) = field.chunk().await.map_err(multipart_error)? {
        if buf.len() + chunk.len() > MAX_TEXT_FIELD {
            return Err(ApiError::unprocessable(
                "bad_field",
                format!("field '{name}' is longer than {MAX_TEXT_FIELD} bytes; it takes a short value"),
            ));
        }
        buf.extend_from_slice(&chunk);
    }
    String::from_utf8(buf).map_err(|_| {
        ApiError::unprocessable("bad_field", format!("field '{name}' is not UTF-8 text"))
    })
}

async fn read_form(mut mp: Multipart) -> Result<Form, ApiError> {
    let mut f = Form::default();
    let mut seen: Vec<String> = Vec::new();
    while let Some(field) = mp.next_field().await.map_err(multipart_error)? {
        let name = field.name().unwrap_or("").to_string();
        if name.is_empty() {
            return Err(ApiError::bad_request("bad_multipart", "a form part has no name"));
        }
        if seen.contains(&name) {
            return Err(ApiError::bad_request(
                "duplicate_field",
                format!("field '{}' is given twice", echo(&name)),
            ));
        }
        seen.push(name.clone());
        match name.as_str() {
            "image" | "label" | "depth" => {
                let bytes = field.bytes().await.map_err(multipart_error)?.to_vec();
                match name.as_str() {
                    "image" => f.image = Some(bytes),
                    "label" => f.label = Some(bytes),
                    _ => f.depth = Some(bytes),
                }
            }
            "method" | "k" | "mode" | "superpixels" | "profile" | "label_ignore" | "include_depth" => {
                let v = read_text(&name, field).await?;
                let v = v.trim().to_string();
                match name.as_str() {
                    "method" => {
                        f.method = Some(match v.as_str() {
                            "auto" => Method::Auto,
                            "model" => Method::Model,
                            _ => return Err(ApiError::unprocessable("bad_field", format!("method must be 'auto' or 'model', got '{}'", echo(&v)))),
                        })
                    }
                    "k" => f.k = Some(parse("k", &v, 2usize, 16)?),
                    "superpixels" => f.superpixels = Some(parse("superpixels", &v, 16usize, 5000)?),
                    // `Profile`'s own parser, as for `freespace label --profile`.
                    "profile" => f.profile = Some(v.parse::<Profile>().map_err(|e| ApiError::unprocessable("bad_field", format!("field 'profile': {}", echo(&e))))?),
                    "label_ignore" => f.label_ignore = Some(parse("label_ignore", &v, 0u16, u16::MAX)?),
                    "mode" => {
                        // `Mode`'s own parser, as for `freespace label --mode`.
                        f.mode = Some(v.parse::<Mode>().map_err(|e| ApiError::unprocessable("bad_field", format!("field 'mode': {}", UnknownMode(echo(&e.0)))))?)
                    }
                    _ => {
                        f.include_depth = Some(match v.as_str() {
                            "true" | "1" | "yes" => true,
                            "false" | "0" | "no" => false,
                            _ => return Err(ApiError::unprocessable("bad_field", format!("include_depth must be true or false, got '{}'", echo(&v)))),
                        })
                    }
                }
            }
            other => {
                return Err(ApiError::bad_request(
                    "unknown_field",
                    format!("unknown field '{}'; expected image, label, depth, method, k, mode, superpixels, profile, label_ignore, include_depth", echo(other)),
                ))
            }
        }
    }
    Ok(f)
}

/// Segments one photo.
#[utoipa::path(
    post,
    path = "/segment",
    request_body(content = SegmentForm, content_type = "multipart/form-data"),
    responses(
        (status = 200, description = "The mask and what produced it (JSON; with `Accept: image/png` the bare mask PNG)", body = SegmentResponse),
        (status = 400, description = "Malformed multipart, missing, unknown or duplicate field", body = ErrorBody),
        (status = 408, description = "The body did not arrive within --body-timeout (or the request within --request-timeout)", body = ErrorBody),
        (status = 413, description = "Body larger than --max-body-bytes or image larger than --max-pixels", body = ErrorBody),
        (status = 415, description = "Not multipart/form-data, or an image that is not JPEG/PNG", body = ErrorBody),
        (status = 422, description = "Corrupt/truncated image, zero-size or tiny image, label/depth of another size, 8-bit depth, bad field value, no segmenter for method=model", body = ErrorBody),
        (status = 503, description = "Queue full, --max-uploads in progress, or not done within --request-timeout: retry after `Retry-After` seconds", body = ErrorBody),
    )
)]
pub async fn segment(
    State(st): State<Arc<AppState>>,
    Extension(RequestId(id)): Extension<RequestId>,
    body_read: Option<Extension<BodyRead>>,
    headers: HeaderMap,
    mp: Result<Multipart, MultipartRejection>,
) -> Result<Response, ApiError> {
    let t0 = Instant::now();
    let ctype = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    if !ctype.to_ascii_lowercase().starts_with("multipart/form-data") {
        return Err(ApiError::unsupported(
            "wrong_content_type",
            format!("POST /segment takes multipart/form-data, got '{}'", echo(ctype)),
        ));
    }
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if let Some(n) = declared {
        if n > st.config.max_body_bytes as u64 {
            return Err(ApiError::too_large(
                "body_too_large",
                format!(
                    "request body is {n} bytes; the limit is {} (--max-body-bytes)",
                    st.config.max_body_bytes
                ),
            ));
        }
    }
    // Uploads are held in memory: at most --max-uploads of them (each up to --max-body-bytes).
    let _upload = st.uploads.clone().try_acquire_owned().map_err(|_| {
        st.metrics.rejected.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        ApiError::overloaded(
            format!(
                "{} uploads are in progress (--max-uploads); retry shortly",
                st.config.max_uploads
            ),
            1,
        )
    })?;
    let mp = mp.map_err(|e| {
        ApiError::bad_request(
            "bad_multipart",
            format!("multipart/form-data without a valid boundary: {}", echo(&e.to_string())),
        )
    })?;
    let form = match st.config.timeouts.body {
        Some(limit) => tokio::time::timeout(limit, read_form(mp)).await.map_err(|_| {
            ApiError::new(
                axum::http::StatusCode::REQUEST_TIMEOUT,
                "body_timeout",
                format!(
                    "the upload did not arrive within {} s (--body-timeout); send it faster, or ask for a longer limit",
                    limit.as_secs_f64()
                ),
            )
        })??,
        None => read_form(mp).await?,
    };
    if let Some(Extension(BodyRead(done))) = body_read {
        done.store(true, std::sync::atomic::Ordering::SeqCst);
    }
    let image = form
        .image
        .ok_or_else(|| ApiError::bad_request("missing_field", "field 'image' (the photo, JPEG or PNG) is required"))?;
    let method = form.method.unwrap_or(Method::Auto);
    if method == Method::Model && st.segmenter.is_none() {
        return Err(no_segmenter());
    }
    let want_png = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|a| a.contains("image/png") && !a.contains("application/json"));
    let job = SegmentJob {
        request_id: id.clone(),
        image,
        label: form.label,
        depth: form.depth,
        method,
        k: form.k,
        mode: form.mode,
        superpixels: form.superpixels,
        profile: form.profile.unwrap_or_default(),
        label_ignore: form.label_ignore,
        want_depth: !want_png && form.include_depth.unwrap_or(true),
    };
    let rx = st.pool.submit(job)?;
    let out = rx
        .await
        .map_err(|_| ApiError::internal("the worker dropped the request"))??;
    let mut timings = out.timings;
    for (stage, v) in [
        ("queue", timings.queue_ms),
        ("decode", timings.decode_ms),
        ("depth", timings.depth_ms),
        ("semantic", timings.semantic_ms),
        ("features", timings.features_ms),
        ("pipeline", timings.pipeline_ms),
        ("segmenter", timings.segmenter_ms),
        ("encode", timings.encode_ms),
        ("worker", timings.worker_ms),
    ] {
        if v > 0.0 {
            st.metrics.stage(stage, v);
        }
    }
    let (w, h) = (out.mask.width(), out.mask.height());
    let free = out.mask.fraction();
    if want_png {
        let mut resp = ([(header::CONTENT_TYPE, "image/png")], out.mask_png).into_response();
        let hs = resp.headers_mut();
        if let Ok(v) = HeaderValue::from_str(&format!("{free:.6}")) {
            hs.insert("x-free-fraction", v);
        }
        if let Some(iou) = out.metrics.as_ref().and_then(|m| m.iou) {
            if let Ok(v) = HeaderValue::from_str(&format!("{iou:.6}")) {
                hs.insert("x-iou", v);
            }
        }
        return Ok(resp);
    }
    let b64 = base64::engine::general_purpose::STANDARD;
    let t_enc = Instant::now();
    let depth = out.depth.map(|(dw, dh, scale, d)| DepthOut {
        width: dw,
        height: dh,
        scale: match scale {
            DepthScale::Metric => "metric".into(),
            DepthScale::Relative => "relative".into(),
        },
        unit: d.unit.into(),
        min: d.min,
        max: d.max,
        png: b64.encode(&d.png),
    });
    let mask_png = b64.encode(&out.mask_png);
    timings.encode_ms += t_enc.elapsed().as_secs_f64() * 1e3;
    timings.total_ms = t0.elapsed().as_secs_f64() * 1e3;
    let body = SegmentResponse {
        request_id: id,
        width: w,
        height: h,
        method,
        mask_png,
        free_fraction: free,
        metrics: out.metrics,
        timings_ms: timings,
        models: out.models,
        notes: out.notes,
        depth,
    };
    Ok(Json(body).into_response())
}
