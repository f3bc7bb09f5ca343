//! A tower layer around every gRPC route that counts each finished call by method and status
//! code (`lmap_requests_total{rpc, code}`) and times it. It sees what no handler sees: calls
//! rejected by the decoder (message size), unknown methods, health and reflection calls, and
//! calls whose client went away (counted as CANCELLED when the response is dropped unfinished).
//! It also refuses calls whose metadata is over the limit, as a counted RESOURCE_EXHAUSTED (the
//! transport's own refusal, HTTP 431, reaches clients as UNKNOWN and is seen by no one).

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Instant;

use http_body::{Body, Frame};
use percent_encoding::{percent_decode, percent_encode, AsciiSet, CONTROLS};
use tonic::Code;

use crate::error::{code_label, decoder_rejection, FIELD_KEY};
use crate::metrics as m;

/// The layer; it also answers calls whose metadata is larger than `max_metadata_bytes`
/// (RESOURCE_EXHAUSTED, field `metadata`) without running them.
#[derive(Debug, Clone, Copy)]
pub struct CountLayer {
    max_metadata_bytes: usize,
}

impl CountLayer {
    /// Counts every call; refuses metadata over `max_metadata_bytes`.
    pub fn new(max_metadata_bytes: usize) -> Self {
        CountLayer { max_metadata_bytes }
    }
}

impl<S> tower::Layer<S> for CountLayer {
    type Service = Count<S>;
    fn layer(&self, inner: S) -> Count<S> {
        Count {
            inner,
            max_metadata_bytes: self.max_metadata_bytes,
        }
    }
}

/// The service made by [`CountLayer`].
#[derive(Debug, Clone)]
pub struct Count<S> {
    inner: S,
    max_metadata_bytes: usize,
}

/// Request header bytes as HTTP/2 counts them for its header list limit.
fn metadata_bytes(h: &http::HeaderMap) -> usize {
    h.iter().map(|(k, v)| k.as_str().len() + v.len() + 32).sum()
}

/// A trailers-only gRPC answer (no body): status, message and field in the headers.
fn refusal(code: Code, field: &'static str, message: &str) -> http::Response<()> {
    let mut r = http::Response::new(());
    let h = r.headers_mut();
    h.insert(
        http::header::CONTENT_TYPE,
        http::HeaderValue::from_static("application/grpc"),
    );
    h.insert("grpc-status", http::HeaderValue::from(code as i32));
    if let Ok(v) = http::HeaderValue::from_str(&format!("{field}: {message}")) {
        h.insert("grpc-message", v);
    }
    h.insert(FIELD_KEY, http::HeaderValue::from_static(field));
    r
}

/// When the call reached this layer, as a request extension: within microseconds of tonic's own
/// `grpc-timeout` timer, which starts just outside it. Deadlines count from here.
#[derive(Debug, Clone, Copy)]
pub struct Arrival(pub Instant);

/// A low-cardinality label for a request path.
pub fn rpc_label(path: &str) -> &'static str {
    match path {
        "/lmap.v1.Planner/GetModelInfo" => "GetModelInfo",
        "/lmap.v1.Planner/StartEpisode" => "StartEpisode",
        "/lmap.v1.Planner/Act" => "Act",
        "/lmap.v1.Planner/EndEpisode" => "EndEpisode",
        "/lmap.v1.Planner/ActStream" => "ActStream",
        "/grpc.health.v1.Health/Check" => "health.Check",
        "/grpc.health.v1.Health/Watch" => "health.Watch",
        p if p.starts_with("/grpc.reflection.") => "reflection",
        _ => "unknown",
    }
}

/// Records one call exactly once (CANCELLED if dropped unfinished).
struct CallGuard {
    rpc: &'static str,
    start: Instant,
    done: bool,
}

impl CallGuard {
    fn finish(&mut self, code: Code) {
        if self.done {
            return;
        }
        self.done = true;
        metrics::counter!(m::REQUESTS, "rpc" => self.rpc, "code" => code_label(code)).increment(1);
        metrics::histogram!(m::REQUEST_SECONDS, "rpc" => self.rpc)
            .record(self.start.elapsed().as_secs_f64());
    }
}

impl Drop for CallGuard {
    fn drop(&mut self) {
        self.finish(Code::Cancelled);
    }
}

fn status_of(headers: &http::HeaderMap) -> Option<Code> {
    let v = headers.get("grpc-status")?;
    let n: i32 = v.to_str().ok()?.trim().parse().ok()?;
    Some(Code::from_i32(n))
}

/// tonic's own decoder rejects oversized or malformed messages before any handler runs; answer
/// those as the service answers every error (see [`decoder_rejection`]). Returns the code
/// answered.
fn name_decoder_field(code: Code, h: &mut http::HeaderMap) -> Code {
    if h.contains_key(FIELD_KEY) {
        return code;
    }
    let msg = h
        .get("grpc-message")
        .map(|v| {
            percent_decode(v.as_bytes())
                .decode_utf8_lossy()
                .into_owned()
        })
        .unwrap_or_default();
    let Some((code, message)) = decoder_rejection(code, &msg) else {
        return code;
    };
    h.insert(FIELD_KEY, http::HeaderValue::from_static("request"));
    h.insert("grpc-status", http::HeaderValue::from(code as i32));
    // gRPC over HTTP/2: grpc-message percent-encodes everything outside 0x20..=0x7E, and '%'.
    const GRPC_MESSAGE: &AsciiSet = &CONTROLS.add(b'%');
    let encoded = percent_encode(message.as_bytes(), GRPC_MESSAGE).to_string();
    if let Ok(v) = http::HeaderValue::from_str(&encoded) {
        h.insert("grpc-message", v);
    }
    code
}

impl<S, ReqBody, ResBody> tower::Service<http::Request<ReqBody>> for Count<S>
where
    S: tower::Service<http::Request<ReqBody>, Response = http::Response<ResBody>>,
    S::Future: Send + 'static,
    ResBody: Body + Unpin + Send + 'static,
{
    type Response = http::Response<CountedBody<ResBody>>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<ReqBody>) -> Self::Future {
        let mut guard = CallGuard {
            rpc: rpc_label(req.uri().path()),
            start: Instant::now(),
            done: false,
        };
        req.extensions_mut().insert(Arrival(guard.start));
        let size = metadata_bytes(req.headers());
        if size > self.max_metadata_bytes {
            let code = Code::ResourceExhausted;
            let message = format!(
                "{size} bytes of request headers exceed the limit of {} (limits.max_metadata_bytes)",
                self.max_metadata_bytes
            );
            tracing::debug!(rpc = guard.rpc, size, "metadata over the limit");
            guard.finish(code);
            let (parts, ()) = refusal(code, "metadata", &message).into_parts();
            // An async block, not `ready(..)`: it holds no `S::Error`, which need not be Send.
            return Box::pin(async move {
                Ok(http::Response::from_parts(
                    parts,
                    CountedBody {
                        inner: None,
                        guard: None,
                    },
                ))
            });
        }
        let fut = self.inner.call(req);
        Box::pin(async move {
            let resp = match fut.await {
                Ok(r) => r,
                Err(e) => {
                    guard.finish(Code::Unknown);
                    return Err(e);
                }
            };
            let (mut parts, body) = resp.into_parts();
            // Trailers-only responses (errors) carry grpc-status in the headers.
            let guard = match status_of(&parts.headers) {
                Some(code) => {
                    let code = name_decoder_field(code, &mut parts.headers);
                    guard.finish(code);
                    None
                }
                None => Some(guard),
            };
            Ok(http::Response::from_parts(
                parts,
                CountedBody {
                    inner: Some(body),
                    guard,
                },
            ))
        })
    }
}

/// A response body that records the call when its trailers (grpc-status) go by; None for an
/// answer the layer made itself (trailers-only, already recorded).
pub struct CountedBody<B> {
    inner: Option<B>,
    guard: Option<CallGuard>,
}

impl<B: Body + Unpin> Body for CountedBody<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let this = &mut *self;
        let Some(inner) = this.inner.as_mut() else {
            return Poll::Ready(None);
        };
        let r = Pin::new(inner).poll_frame(cx);
        match r {
            Poll::Ready(Some(Ok(mut frame))) => {
                if let Some(t) = frame.trailers_mut() {
                    let code = name_decoder_field(status_of(t).unwrap_or(Code::Unknown), t);
                    if let Some(mut g) = this.guard.take() {
                        g.finish(code);
                    }
                }
                Poll::Ready(Some(Ok(frame)))
            }
            Poll::Ready(Some(Err(e))) => {
                if let Some(mut g) = this.guard.take() {
                    g.finish(Code::Internal);
                }
                Poll::Ready(Some(Err(e)))
            }
            Poll::Ready(None) => {
                if let Some(mut g) = this.guard.take() {
                    g.finish(Code::Ok);
                }
                Poll::Ready(None)
            }
            Poll::Pending => Poll::Pending,
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.as_ref().is_none_or(|b| b.is_end_stream())
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner
            .as_ref()
            .map_or_else(|| http_body::SizeHint::with_exact(0), |b| b.size_hint())
    }
}
