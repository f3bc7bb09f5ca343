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
use tonic::metadata::MetadataValue;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use super::core::{stream_episode, validate_episode_id, Core};
use crate::error::{decoder_rejection, FIELD_KEY};
use crate::layer::Arrival;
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

/// Parses a `grpc-timeout` header value (`<1 to 8 ASCII digits><H|M|S|m|u|n>`).
pub fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    if !(2..=9).contains(&v.len()) || !v.is_ascii() {
        return None;
    }
    let (digits, unit) = v.split_at(v.len() - 1);
    if !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    timeout_unit(digits.parse().ok()?, unit)
}

/// `n` of a `grpc-timeout` unit, None for an unknown unit.
pub fn timeout_unit(n: u64, unit: &str) -> Option<Duration> {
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

type Answer = Result<proto::StreamResponse, Status>;
type ResponseStream = Pin<Box<dyn Stream<Item = Answer> + Send>>;

/// The last message of each episode of one stream, so that the next one waits for it. Bounded:
/// entries whose message has finished are dropped once the map outgrows the messages that can
/// be in flight, so a stream of ever-new ids costs no more than [`STREAM_IN_FLIGHT`]-ish entries.
#[derive(Default)]
struct EpisodeOrder {
    last: HashMap<String, oneshot::Receiver<()>>,
}

impl EpisodeOrder {
    /// Registers a message of `id`: what it must wait for, and the sender that marks it done.
    fn follow(&mut self, id: &str) -> (Option<oneshot::Receiver<()>>, oneshot::Sender<()>) {
        if self.last.len() >= 4 * STREAM_IN_FLIGHT {
            // A finished (or abandoned) message's receiver is closed or holds its signal.
            self.last
                .retain(|_, rx| matches!(rx.try_recv(), Err(oneshot::error::TryRecvError::Empty)));
        }
        let (tx, rx) = oneshot::channel();
        (self.last.insert(id.to_string(), rx), tx)
    }

    #[cfg(test)]
    fn len(&self) -> usize {
        self.last.len()
    }
}

/// A stream message tonic's decoder rejected, answered as the service answers it everywhere.
fn decoder_status(status: Status) -> Status {
    match decoder_rejection(status.code(), status.message()) {
        Some((code, message)) => {
            let mut s = Status::new(code, message);
            s.metadata_mut()
                .insert(FIELD_KEY, MetadataValue::from_static("request"));
            s
        }
        None => status,
    }
}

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
        Ok(Response::new(self.core.model_info(request.into_inner())?))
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
        let arrived = request
            .extensions()
            .get::<Arrival>()
            .map_or_else(Instant::now, |a| a.0);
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
        let max_id = self.core.cfg.limits.max_episode_id_len as usize;
        // Every accepted message's answer goes through `order` (request order), and so does the
        // status that ends the stream: it is sent only after every earlier answer.
        let (order_tx, mut order_rx) = mpsc::channel::<oneshot::Receiver<Answer>>(STREAM_IN_FLIGHT);
        let (out_tx, out_rx) = mpsc::channel(STREAM_IN_FLIGHT);
        let core = self.core.clone();
        tokio::spawn(
            async move {
                let mut episodes = EpisodeOrder::default();
                while let Some(item) = input.next().await {
                    let (tx, rx) = oneshot::channel();
                    if order_tx.send(rx).await.is_err() {
                        break;
                    }
                    let msg = match item {
                        Ok(msg) => msg,
                        Err(status) => {
                            // A malformed or oversized message ends the stream with its status.
                            let _ = tx.send(Err(decoder_status(status)));
                            break;
                        }
                    };
                    // Messages of one episode run one after the other (in request order); those
                    // of different episodes run concurrently. Only valid ids are remembered:
                    // an invalid one is answered with its error without waiting for anything.
                    let id =
                        stream_episode(&msg).filter(|id| validate_episode_id(id, max_id).is_ok());
                    let (prev, done) = match id.map(|id| episodes.follow(id)) {
                        Some((prev, done)) => (prev, Some(done)),
                        None => (None, None),
                    };
                    let core = core.clone();
                    tokio::spawn(
                        async move {
                            if let Some(p) = prev {
                                let _ = p.await;
                            }
                            let _ = tx.send(Ok(core.stream_message(msg).await));
                            if let Some(d) = done {
                                let _ = d.send(());
                            }
                        }
                        .in_current_span(),
                    );
                }
            }
            .instrument(span),
        );
        tokio::spawn(async move {
            while let Some(rx) = order_rx.recv().await {
                let Ok(answer) = rx.await else { continue };
                let last = answer.is_err();
                if out_tx.send(answer).await.is_err() || last {
                    break;
                }
            }
        });
        Ok(Response::new(
            Box::pin(ReceiverStream::new(out_rx)) as ResponseStream
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeouts_parse_only_digits_and_a_unit() {
        assert_eq!(parse_grpc_timeout("100m"), Some(Duration::from_millis(100)));
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        for bad in ["5é", "+5S", "5", "S", "123456789S", "5x", "-5m"] {
            assert_eq!(parse_grpc_timeout(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn a_stream_of_ever_new_episode_ids_keeps_a_bounded_order_map() {
        let mut order = EpisodeOrder::default();
        let mut running = Vec::new();
        for i in 0..10_000 {
            let (prev, done) = order.follow(&format!("ep-{i}"));
            assert!(prev.is_none());
            // Messages finish (their done fires) except a few that stay in flight.
            if i % 1000 == 0 {
                running.push(done);
            } else {
                let _ = done.send(());
            }
        }
        assert!(order.len() <= 4 * STREAM_IN_FLIGHT + 1, "{}", order.len());
        // A message of an episode still in flight waits for it.
        let (prev, _) = order.follow("ep-9000");
        let mut prev = prev.expect("ep-9000 is in flight");
        assert!(matches!(
            prev.try_recv(),
            Err(oneshot::error::TryRecvError::Empty)
        ));
    }
}
