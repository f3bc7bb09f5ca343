//! The request validation of the handlers as one entry point over arbitrary bytes, shared by
//! the cargo-fuzz target `request_validation` (`fuzz/`) and the stable corpus replay
//! (`server/tests/fuzz_corpus.rs`); docs/fuzzing.md describes both.
//!
//! [`request_validation`] decodes the input as a request message (prost, as tonic would) and
//! runs it through the same [`Core`] methods the gRPC handlers call, on a core whose executor
//! has no planner thread ([`crate::executor::Executor::stopped`]): an Act that passes every check reaches the
//! hand-off to the planner thread and comes back UNAVAILABLE ("the planner thread is not
//! running"), which is how this module tells an accepted Act from a rejected one.
//!
//! It panics when a property does not hold, so that libFuzzer and the tests both see it:
//! - nothing in the validation panics;
//! - every rejection maps to a `Status` whose `lmap-error-field` trailer names a field of the
//!   request (and whose message starts with that field);
//! - an Act is accepted exactly when an independent reading of the limits says it is valid, and
//!   a rejected one names a field that is in fact invalid;
//! - accepted overrides give a config the planner accepts, equal to the server's settings with
//!   the overrides merged in, and reported settings applied again give the same config.
//!
//! The first byte selects the message (`mode & 7`) and two switches (`mode & 8`: an observation
//! normalizer with extreme statistics; `mode & 16`: the server is draining); the rest is the
//! encoded message.

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use prost::Message;
use tonic::Status;

use super::core::{validate_episode_id, Core, ModelIdentity, ObsNormalizer};
use super::grpc::{parse_grpc_timeout, timeout_unit};
use super::settings::{apply_overrides, settings_of, SETTINGS};
use crate::config::ServerConfig;
use crate::error::{ServeError, FIELD_KEY};
use crate::proto;
use crate::repository::{Models, ServedModel};
use crate::sessions::{SessionLimits, Sessions};
use lmap_planner::ModelSpec;

/// The model sizes the fuzzed core serves.
pub const SPEC: ModelSpec = ModelSpec {
    obs_dim: 3,
    act_dim: 2,
    macro_len: 3,
    codebook_size: 32,
};

/// The message the first byte selects (`mode & 7`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// `StartEpisodeRequest` (0, 5).
    Start,
    /// `PlannerSettings` as overrides, directly and through StartEpisode (1, 6).
    Settings,
    /// `ActRequest` with its episode opened first when its id is valid (2, 7).
    ActOpen,
    /// `ActRequest` against an empty session table (3).
    Act,
    /// A `grpc-timeout` header value (4; UTF-8, lossy).
    Timeout,
}

impl Mode {
    /// The mode of a first byte.
    pub fn of(b: u8) -> Mode {
        match b & 7 {
            0 | 5 => Mode::Start,
            1 | 6 => Mode::Settings,
            2 | 7 => Mode::ActOpen,
            3 => Mode::Act,
            _ => Mode::Timeout,
        }
    }

    /// The first byte of an input of this mode (without switches).
    pub fn byte(self) -> u8 {
        match self {
            Mode::Start => 0,
            Mode::Settings => 1,
            Mode::ActOpen => 2,
            Mode::Act => 3,
            Mode::Timeout => 4,
        }
    }
}

/// Switch bit of the first byte: the core normalizes observations with extreme statistics.
pub const NORMALIZER: u8 = 8;
/// Switch bit of the first byte: the core is draining.
pub const DRAINING: u8 = 16;

/// The message of an Act that passed every check (see the module header).
const ACCEPTED: &str = "server: the planner thread is not running";

/// The fields a StartEpisode rejection may name (besides `overrides.<setting>`).
const START_FIELDS: &[&str] = &[
    "episode_id",
    "default_budget_ms",
    "overrides",
    "model",
    "server",
];
/// The fields an Act rejection may name.
const ACT_FIELDS: &[&str] = &[
    "episode_id",
    "observation",
    "budget_ms",
    "max_iterations",
    "execute_actions",
];

/// Runs one fuzz input; panics when a property of the module header does not hold.
pub fn request_validation(data: &[u8]) {
    let Some((&first, body)) = data.split_first() else {
        return;
    };
    let core = core(first);
    match Mode::of(first) {
        Mode::Start => {
            if let Ok(req) = proto::StartEpisodeRequest::decode(body) {
                start(&core, req);
            }
        }
        Mode::Settings => {
            if let Ok(overrides) = proto::PlannerSettings::decode(body) {
                settings(&core, overrides);
            }
        }
        Mode::ActOpen => {
            if let Ok(req) = proto::ActRequest::decode(body) {
                act(&core, req, true);
            }
        }
        Mode::Act => {
            if let Ok(req) = proto::ActRequest::decode(body) {
                act(&core, req, false);
            }
        }
        Mode::Timeout => timeout(body),
    }
}

/// A fresh core with the default configuration, [`SPEC`] and no planner thread.
fn core(first: u8) -> Core {
    let mut cfg = ServerConfig::default();
    cfg.planner.max_nodes = cfg.planner.max_nodes.min(cfg.limits.max_tree_nodes);
    let l = &cfg.limits;
    let sessions = Sessions::new(SessionLimits {
        max_sessions: l.max_sessions as usize,
        idle_ttl: Duration::from_secs(l.session_idle_ttl_s as u64),
        global_max_nodes: l.global_max_nodes,
        remembered: l.remembered_ids as usize,
    });
    // Finite statistics whose z-scores overflow, vanish or go subnormal.
    let normalizer = (first & NORMALIZER != 0).then(|| ObsNormalizer {
        mean: vec![0.5, -3.0e38, 0.0],
        std: vec![2.0, 1.0e-30, 1.0e-45],
    });
    let identity = ModelIdentity {
        env_id: "fuzz".into(),
        name: "fuzz".into(),
        digest: "sha256:fuzz".into(),
        precision: "f32".into(),
        precision_reason: "fuzz".into(),
        decoder_heads: 1,
    };
    let model = ServedModel::stopped("fuzz", SPEC, identity, normalizer);
    let core = Core::new(cfg, Arc::new(Models::new(vec![model])), sessions);
    if first & DRAINING != 0 {
        core.draining
            .store(true, std::sync::atomic::Ordering::Relaxed);
    }
    core
}

/// Checks a rejection's status: code, `lmap-error-field` trailer, message; returns the field.
fn rejected(e: &ServeError, allowed: &[&str]) -> String {
    assert!(
        !matches!(e, ServeError::Internal(_)),
        "validation answered INTERNAL: {e}"
    );
    let field = e.field().to_string();
    let status = Status::from(e.clone());
    assert_eq!(status.code(), e.code());
    let trailer = status
        .metadata()
        .get(FIELD_KEY)
        .unwrap_or_else(|| panic!("{e}: no {FIELD_KEY} trailer"));
    assert_eq!(trailer.to_str().ok(), Some(field.as_str()), "{e}");
    assert!(
        status.message().starts_with(&format!("{field}: ")),
        "the message {:?} does not start with its field {field:?}",
        status.message()
    );
    let overrides = field
        .strip_prefix("overrides.")
        .is_some_and(|w| allowed.contains(&"overrides") && SETTINGS.iter().any(|s| s.wire == w));
    assert!(
        overrides || allowed.contains(&field.as_str()),
        "{e}: {field:?} is not a field of the request"
    );
    field
}

/// Runs a handler's future to its end on this thread's current-thread runtime (the Act
/// handler's deadline is a tokio timer); the stopped executor answers at once.
fn now<F: Future>(f: F) -> F::Output {
    thread_local! {
        static RUNTIME: tokio::runtime::Runtime = tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()
            .expect("a current-thread runtime");
    }
    RUNTIME.with(|rt| rt.block_on(f))
}

fn start(core: &Core, req: proto::StartEpisodeRequest) {
    let draining = core.draining.load(std::sync::atomic::Ordering::Relaxed);
    let direct = apply_overrides(
        &core.cfg.planner,
        &req.overrides.clone().unwrap_or_default(),
        &core.cfg,
        &SPEC,
    );
    match core.start_episode(req.clone()) {
        Err(e) => {
            let field = rejected(&e, START_FIELDS);
            if field == "server" {
                assert!(draining, "{e}");
            }
            if field.starts_with("overrides") {
                assert_eq!(
                    direct.as_ref().err(),
                    Some(&e),
                    "StartEpisode and apply_overrides disagree"
                );
            }
        }
        Ok(resp) => {
            assert!(!draining, "a draining server opened {}", resp.episode_id);
            let l = &core.cfg.limits;
            validate_episode_id(&resp.episode_id, l.max_episode_id_len as usize)
                .expect("the opened episode id is valid");
            if !req.episode_id.is_empty() {
                assert_eq!(resp.episode_id, req.episode_id);
            }
            assert!((l.min_budget_ms..=l.max_budget_ms).contains(&resp.default_budget_ms));
            let c = direct.expect("StartEpisode accepted overrides that apply_overrides rejects");
            assert_eq!(resp.settings, Some(settings_of(&c)));
            if let Some(seed) = req.seed {
                assert_eq!(resp.seed, seed);
            }
            let ended = core.end_episode(proto::EndEpisodeRequest {
                episode_id: resp.episode_id,
            });
            assert_eq!(ended.map(|r| r.decisions), Ok(0));
        }
    }
}

fn settings(core: &Core, overrides: proto::PlannerSettings) {
    let base = &core.cfg.planner;
    match apply_overrides(base, &overrides, &core.cfg, &SPEC) {
        Err(e) => {
            let field = rejected(&e, &["overrides"]);
            // The same through the handler (not draining: then it answers `server` first).
            if !core.draining.load(std::sync::atomic::Ordering::Relaxed) {
                let req = proto::StartEpisodeRequest {
                    overrides: Some(overrides),
                    seed: Some(0),
                    ..Default::default()
                };
                let e2 = core
                    .start_episode(req)
                    .expect_err("StartEpisode accepted them");
                assert_eq!(e2.field(), field);
            }
        }
        Ok(c) => {
            c.validate(&SPEC)
                .expect("accepted overrides give a config the planner accepts");
            // The server's settings with the set fields replaced (protobuf merge semantics).
            let mut want = settings_of(base);
            want.merge(overrides.encode_to_vec().as_slice())
                .expect("re-encoded settings decode");
            assert_eq!(
                settings_of(&c),
                want,
                "the overrides are not what was applied"
            );
            let again = apply_overrides(base, &settings_of(&c), &core.cfg, &SPEC);
            assert_eq!(
                again.as_ref(),
                Ok(&c),
                "reported settings do not round-trip"
            );
        }
    }
}

/// The fuzz model's normalizer.
fn normalizer_of(core: &Core) -> Option<ObsNormalizer> {
    core.models.all()[0].normalizer.clone()
}

/// Which fields of an Act an independent reading of the limits finds invalid.
fn invalid_act_fields(core: &Core, req: &proto::ActRequest, open: bool) -> Vec<&'static str> {
    let l = &core.cfg.limits;
    let mut bad = Vec::new();
    let id_ok = (1..=l.max_episode_id_len as usize).contains(&req.episode_id.len())
        && req
            .episode_id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"._:-".contains(&b));
    if !id_ok || !open {
        bad.push("episode_id");
    }
    let obs_ok = req.observation.len() == SPEC.obs_dim
        && req.observation.iter().all(|x| x.is_finite())
        && match &normalizer_of(core) {
            Some(n) => req
                .observation
                .iter()
                .zip(n.mean.iter().zip(&n.std))
                .all(|(x, (m, s))| ((x - m) / s).is_finite()),
            None => true,
        };
    if !obs_ok {
        bad.push("observation");
    }
    if req
        .budget_ms
        .is_some_and(|b| b < l.min_budget_ms || b > l.max_budget_ms)
    {
        bad.push("budget_ms");
    }
    if req
        .max_iterations
        .is_some_and(|v| v == 0 || v > l.max_iterations)
    {
        bad.push("max_iterations");
    }
    if req
        .execute_actions
        .is_some_and(|v| v == 0 || v > SPEC.macro_len as u32)
    {
        bad.push("execute_actions");
    }
    bad
}

fn act(core: &Core, req: proto::ActRequest, open_first: bool) {
    let l = &core.cfg.limits;
    let mut open = false;
    if open_first && validate_episode_id(&req.episode_id, l.max_episode_id_len as usize).is_ok() {
        core.draining
            .store(false, std::sync::atomic::Ordering::Relaxed);
        let started = core.start_episode(proto::StartEpisodeRequest {
            episode_id: req.episode_id.clone(),
            seed: Some(0),
            ..Default::default()
        });
        assert!(started.is_ok(), "opening {:?}: {started:?}", req.episode_id);
        open = true;
    }
    let bad = invalid_act_fields(core, &req, open);
    let id = req.episode_id.clone();
    // No grpc-timeout: a deadline would make the answer depend on how busy the machine is.
    let r = now(core.act(req, None, Instant::now()));
    let e = match r {
        Ok(resp) => panic!("an Act was answered with no planner thread: {resp:?}"),
        Err(e) => e,
    };
    if e.to_string() == ACCEPTED {
        assert!(bad.is_empty(), "an Act with invalid {bad:?} was accepted");
        // The search went back into its session: the episode is idle and open.
        assert_eq!(core.sessions.in_flight(), 0);
        assert!(core.sessions.get(&id).is_ok());
        return;
    }
    let field = rejected(&e, ACT_FIELDS);
    assert!(
        bad.contains(&field.as_str()),
        "{e}: rejected on {field:?}, but the invalid fields are {bad:?}"
    );
    assert_eq!(
        core.sessions.in_flight(),
        0,
        "a rejected Act kept its search"
    );
}

/// The `grpc-timeout` header as the Act handler reads it: a metadata value, as text (visible
/// ASCII only), parsed by [`parse_grpc_timeout`].
fn timeout(bytes: &[u8]) {
    let Ok(value) = tonic::metadata::AsciiMetadataValue::try_from(bytes) else {
        return;
    };
    let mut md = tonic::metadata::MetadataMap::new();
    md.insert("grpc-timeout", value);
    let Some(v) = md.get("grpc-timeout").and_then(|v| v.to_str().ok()) else {
        return;
    };
    let got = parse_grpc_timeout(v);
    // The grammar, read independently of the parser: 1 to 8 ASCII digits and a unit letter.
    let want = || -> Option<Duration> {
        let b = v.as_bytes();
        if !(2..=9).contains(&b.len()) || !b[..b.len() - 1].iter().all(u8::is_ascii_digit) {
            return None;
        }
        let (digits, unit) = v.split_at(v.len() - 1);
        timeout_unit(digits.parse().ok()?, unit)
    };
    assert_eq!(got, want(), "grpc-timeout {v:?}");
}

/// Seeds of [`request_validation`]: one or more valid and near-miss messages of every mode.
pub fn seeds() -> Vec<(String, Vec<u8>)> {
    let with = |first: u8, msg: &dyn Fn() -> Vec<u8>| [&[first][..], &msg()].concat();
    let defaults = settings_of(&ServerConfig::default_planner());
    let act = |obs: Vec<f32>| proto::ActRequest {
        episode_id: "ep-1".into(),
        observation: obs,
        budget_ms: Some(50),
        max_iterations: Some(10),
        execute_actions: Some(2),
    };
    let start = proto::StartEpisodeRequest {
        episode_id: "ep-1".into(),
        default_budget_ms: Some(100),
        seed: Some(7),
        overrides: Some(proto::PlannerSettings {
            depth: Some(2),
            selection: Some("puct".into()),
            exploration: Some(1.5),
            ..Default::default()
        }),
        // The only model: the committed seeds predate the field.
        model: String::new(),
    };
    let bad_settings = proto::PlannerSettings {
        root_candidates: Some(0),
        compat: Some("best".into()),
        widening_alpha: Some(f32::NAN),
        ..Default::default()
    };
    let timeout = |s: &str| [&[Mode::Timeout.byte()][..], s.as_bytes()].concat();
    vec![
        ("start-empty".into(), vec![Mode::Start.byte()]),
        (
            "start".into(),
            with(Mode::Start.byte(), &|| start.encode_to_vec()),
        ),
        (
            "start-draining".into(),
            with(Mode::Start.byte() | DRAINING, &|| start.encode_to_vec()),
        ),
        (
            "settings-defaults".into(),
            with(Mode::Settings.byte(), &|| defaults.encode_to_vec()),
        ),
        (
            "settings-bad".into(),
            with(Mode::Settings.byte(), &|| bad_settings.encode_to_vec()),
        ),
        (
            "act-open".into(),
            with(Mode::ActOpen.byte(), &|| {
                act(vec![0.1, 0.2, 0.3]).encode_to_vec()
            }),
        ),
        (
            "act-open-normalized".into(),
            with(Mode::ActOpen.byte() | NORMALIZER, &|| {
                act(vec![1.0, -2.0, 0.0]).encode_to_vec()
            }),
        ),
        (
            "act-open-nan".into(),
            with(Mode::ActOpen.byte(), &|| {
                act(vec![0.1, f32::NAN, 0.3]).encode_to_vec()
            }),
        ),
        (
            "act-unknown".into(),
            with(Mode::Act.byte(), &|| act(vec![0.1, 0.2]).encode_to_vec()),
        ),
        ("timeout-ms".into(), timeout("100m")),
        ("timeout-long".into(), timeout("99999999H")),
    ]
}
