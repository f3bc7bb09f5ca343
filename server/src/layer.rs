//! A tower layer around every gRPC route that counts each finished call by method and status
//! code (`lmap_requests_total{rpc, code}`) and times it. It sees what no handler sees: calls
//! rejected by the decoder (message size), unknown methods, health and reflection calls, and
//! calls whose client went away (counted as CANCELLED when the response is dropped unfinished).

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Instant;

use http_body::{Body, Frame};
use tonic::Code;

use crate::error::{code_label, FIELD_KEY};
use crate::metrics as m;

/// The layer.
#[derive(Debug, Clone, Copy, Default)]
pub struct CountLayer;

impl<S> tower::Layer<S> for CountLayer {
    type Service = Count<S>;
    fn layer(&self, inner: S) -> Count<S> {
        Count { inner }
    }
}

/// The service made by [`CountLayer`].
#[derive(Debug, Clone)]
pub struct Count<S> {
    inner: S,
}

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

/// tonic's own decoder rejects oversized or malformed messages before any handler runs; give
/// those statuses the field (`request`) like every other error of the service.
fn name_decoder_field(code: Code, h: &mut http::HeaderMap) {
    if h.contains_key(FIELD_KEY)
        || !matches!(
            code,
            Code::OutOfRange | Code::Internal | Code::InvalidArgument
        )
    {
        return;
    }
    h.insert(FIELD_KEY, http::HeaderValue::from_static("request"));
    let msg = h
        .get("grpc-message")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    if let Ok(v) = http::HeaderValue::from_str(&format!("request: {msg}")) {
        h.insert("grpc-message", v);
    }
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

    fn call(&mut self, req: http::Request<ReqBody>) -> Self::Future {
        let mut guard = CallGuard {
            rpc: rpc_label(req.uri().path()),
            start: Instant::now(),
            done: false,
        };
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
                    name_decoder_field(code, &mut parts.headers);
                    guard.finish(code);
                    None
                }
                None => Some(guard),
            };
            Ok(http::Response::from_parts(
                parts,
                CountedBody { inner: body, guard },
            ))
        })
    }
}

/// A response body that records the call when its trailers (grpc-status) go by.
pub struct CountedBody<B> {
    inner: B,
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
        let r = Pin::new(&mut this.inner).poll_frame(cx);
        match &r {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(t) = frame.trailers_ref() {
                    if let Some(mut g) = this.guard.take() {
                        g.finish(status_of(t).unwrap_or(Code::Unknown));
                    }
                }
            }
            Poll::Ready(Some(Err(_))) => {
                if let Some(mut g) = this.guard.take() {
                    g.finish(Code::Internal);
                }
            }
            Poll::Ready(None) => {
                if let Some(mut g) = this.guard.take() {
                    g.finish(Code::Ok);
                }
            }
            Poll::Pending => {}
        }
        r
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}
