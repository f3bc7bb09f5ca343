//! The tonic plumbing of `lmap.v1.Planner`: one `tracing` span per call, authentication, the
//! `grpc-timeout` header, and `ActStream` (messages of one episode in order, of different
//! episodes concurrently, answers in request order). What each call does is [`Core`]'s.

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use super::core::{stream_episode, Core};
use crate::proto::{self, planner_server::Planner};

/// The tonic service.
#[derive(Clone)]
pub struct PlannerService {
    core: Arc<Core>,
}

impl PlannerService {
    pub(crate) fn new(core: Arc<Core>) -> Self {
        PlannerService { core }
    }
}

/// Parses a `grpc-timeout` header value (`<digits><H|M|S|m|u|n>`).
pub fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    if v.len() < 2 || v.len() > 9 {
        return None;
    }
    let (digits, unit) = v.split_at(v.len() - 1);
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

fn grpc_timeout(md: &tonic::metadata::MetadataMap) -> Option<Duration> {
    md.get("grpc-timeout")
        .and_then(|v| v.to_str().ok())
        .and_then(parse_grpc_timeout)
}

type ResponseStream = Pin<Box<dyn Stream<Item = Result<proto::StreamResponse, Status>> + Send>>;

/// Messages of one ActStream processed concurrently (answers stay in request order).
const STREAM_IN_FLIGHT: usize = 64;

#[tonic::async_trait]
impl Planner for PlannerService {
    async fn get_model_info(
        &self,
        request: Request<proto::GetModelInfoRequest>,
    ) -> Result<Response<proto::ModelInfo>, Status> {
        let span = tracing::info_span!("GetModelInfo");
        let _e = span.enter();
        self.core.check_auth(request.metadata())?;
        Ok(Response::new(self.core.model_info()))
    }

    async fn start_episode(
        &self,
        request: Request<proto::StartEpisodeRequest>,
    ) -> Result<Response<proto::StartEpisodeResponse>, Status> {
        let span = tracing::info_span!("StartEpisode", episode_id = tracing::field::Empty);
        let _e = span.enter();
        self.core.check_auth(request.metadata())?;
        let r = self.core.start_episode(request.into_inner());
        if let Err(e) = &r {
            tracing::debug!(error = %e, "StartEpisode failed");
        }
        Ok(Response::new(r?))
    }

    async fn act(
        &self,
        request: Request<proto::ActRequest>,
    ) -> Result<Response<proto::ActResponse>, Status> {
        let arrived = Instant::now();
        let span = tracing::info_span!(
            "Act",
            episode_id = %request.get_ref().episode_id.chars().take(64).collect::<String>(),
            budget_ms = tracing::field::Empty,
            iterations = tracing::field::Empty,
            nodes = tracing::field::Empty,
        );
        let core = self.core.clone();
        async move {
            core.check_auth(request.metadata())?;
            let timeout = grpc_timeout(request.metadata());
            let r = core.act(request.into_inner(), timeout, arrived).await;
            if let Err(e) = &r {
                tracing::debug!(error = %e, "Act failed");
            }
            Ok(Response::new(r?))
        }
        .instrument(span)
        .await
    }

    async fn end_episode(
        &self,
        request: Request<proto::EndEpisodeRequest>,
    ) -> Result<Response<proto::EndEpisodeResponse>, Status> {
        let span = tracing::info_span!("EndEpisode", episode_id = %request.get_ref().episode_id.chars().take(64).collect::<String>());
        let _e = span.enter();
        self.core.check_auth(request.metadata())?;
        Ok(Response::new(self.core.end_episode(request.into_inner())?))
    }

    type ActStreamStream = ResponseStream;

    async fn act_stream(
        &self,
        request: Request<Streaming<proto::StreamRequest>>,
    ) -> Result<Response<Self::ActStreamStream>, Status> {
        self.core.check_auth(request.metadata())?;
        let span = tracing::info_span!("ActStream");
        let mut input = request.into_inner();
        let (order_tx, mut order_rx) =
            mpsc::channel::<oneshot::Receiver<proto::StreamResponse>>(STREAM_IN_FLIGHT);
        let (out_tx, out_rx) = mpsc::channel(STREAM_IN_FLIGHT);
        let core = self.core.clone();
        let reader_out = out_tx.clone();
        tokio::spawn(
            async move {
                // Messages of one episode run one after the other (in request order); those of
                // different episodes run concurrently.
                let mut last: HashMap<String, oneshot::Receiver<()>> = HashMap::new();
                while let Some(item) = input.next().await {
                    match item {
                        Ok(msg) => {
                            let (tx, rx) = oneshot::channel();
                            if order_tx.send(rx).await.is_err() {
                                break;
                            }
                            let (done_tx, done_rx) = oneshot::channel::<()>();
                            let prev = match stream_episode(&msg) {
                                Some(id) => last.insert(id.to_string(), done_rx),
                                None => None,
                            };
                            let core = core.clone();
                            tokio::spawn(
                                async move {
                                    if let Some(p) = prev {
                                        let _ = p.await;
                                    }
                                    let _ = tx.send(core.stream_message(msg).await);
                                    let _ = done_tx.send(());
                                }
                                .in_current_span(),
                            );
                        }
                        Err(status) => {
                            // A malformed or oversized message ends the stream with its status.
                            let _ = reader_out.send(Err(status)).await;
                            break;
                        }
                    }
                }
            }
            .instrument(span),
        );
        tokio::spawn(async move {
            while let Some(rx) = order_rx.recv().await {
                let Ok(resp) = rx.await else { continue };
                if out_tx.send(Ok(resp)).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(
            Box::pin(ReceiverStream::new(out_rx)) as ResponseStream
        ))
    }
}
