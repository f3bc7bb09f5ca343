//! Episode sessions: one warm [`EpisodeSearch`] per open episode, an idle TTL, a cap on open
//! episodes, a global node budget (least recently used idle episodes are evicted beyond it), one
//! Act at a time per episode, and a bounded memory of closed ids so that NOT_FOUND can say
//! whether an id was ended, expired, evicted or never known.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use crate::error::{Gone, ServeError};
use crate::executor::Placement;
use crate::metrics as m;
use crate::repository::ServedModel;
use lmap_planner::{EpisodeSearch, PlannerConfig};

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Where an Act's search comes from and goes back to (the episode's session); the executor
/// holds one per job.
pub trait SearchSlot: Send + Sync {
    /// Puts the search back and frees the episode for the next Act. `decided` is Some(actions
    /// the client will execute) when a decision was delivered; returns the episode's decision
    /// count.
    fn put_back(&self, search: EpisodeSearch, decided: Option<usize>) -> u64;
}

/// Mutable state of one episode.
struct Inner {
    /// The warm search; None while an Act holds it.
    search: Option<EpisodeSearch>,
    decisions: u64,
    /// Actions of the last macro the client said it would execute (the next Act's
    /// `executed_actions`).
    executed_next: usize,
    last_used: Instant,
    /// Nodes of the tree, as last reported.
    nodes: usize,
    /// The episode was closed (its tree is freed; a late put_back drops the search).
    closed: bool,
}

/// One open episode.
pub struct Session {
    /// The episode id.
    pub id: String,
    /// Seed of its search RNG.
    pub seed: u64,
    /// Budget of an Act that sets none.
    pub default_budget_ms: u32,
    /// Its planner settings.
    pub settings: PlannerConfig,
    /// Its planner thread, for as long as the session lives.
    pub placement: Placement,
    /// The model (version) it plans with, to its end.
    pub model: Arc<ServedModel>,
    inner: Mutex<Inner>,
    total_nodes: Arc<AtomicI64>,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session").field("id", &self.id).finish()
    }
}

/// What an Act takes out of a session.
pub struct Taken {
    /// The search.
    pub search: EpisodeSearch,
    /// Actions executed since the previous decision.
    pub executed: usize,
}

impl Session {
    /// Takes the search for one Act, or FAILED_PRECONDITION busy.
    pub fn take(&self) -> Result<Taken, ServeError> {
        let mut g = lock(&self.inner);
        g.last_used = Instant::now();
        match g.search.take() {
            Some(search) => Ok(Taken {
                search,
                executed: g.executed_next,
            }),
            None => Err(ServeError::Busy(self.id.clone())),
        }
    }

    /// Puts back a search that was taken but never used (the Act was rejected before its
    /// search started).
    pub fn restore(&self, search: EpisodeSearch) {
        let mut g = lock(&self.inner);
        if !g.closed {
            g.search = Some(search);
        }
    }

    /// Decisions made so far.
    pub fn decisions(&self) -> u64 {
        lock(&self.inner).decisions
    }

    fn idle_since(&self) -> Option<Instant> {
        let g = lock(&self.inner);
        g.search.as_ref().map(|_| g.last_used)
    }

    fn nodes(&self) -> usize {
        lock(&self.inner).nodes
    }

    fn release_nodes(&self) {
        let mut g = lock(&self.inner);
        g.closed = true;
        let n = std::mem::take(&mut g.nodes);
        self.total_nodes.fetch_sub(n as i64, Ordering::Relaxed);
        metrics::gauge!(m::TREE_NODES_TOTAL).set(self.total_nodes.load(Ordering::Relaxed) as f64);
        // Free the tree now, not when the last Arc goes.
        g.search = None;
    }
}

impl SearchSlot for Session {
    fn put_back(&self, search: EpisodeSearch, decided: Option<usize>) -> u64 {
        let mut g = lock(&self.inner);
        if decided.is_some() {
            g.decisions += 1;
        }
        if g.closed {
            return g.decisions;
        }
        let nodes = search.nodes();
        self.total_nodes
            .fetch_add(nodes as i64 - g.nodes as i64, Ordering::Relaxed);
        metrics::gauge!(m::TREE_NODES_TOTAL).set(self.total_nodes.load(Ordering::Relaxed) as f64);
        g.nodes = nodes;
        g.search = Some(search);
        g.last_used = Instant::now();
        g.executed_next = decided.unwrap_or(0);
        g.decisions
    }
}

/// Limits of the session table.
#[derive(Debug, Clone)]
pub struct SessionLimits {
    /// Open episodes at most.
    pub max_sessions: usize,
    /// Idle time before expiry.
    pub idle_ttl: Duration,
    /// Nodes of all trees at most.
    pub global_max_nodes: u64,
    /// Closed ids remembered.
    pub remembered: usize,
}

#[derive(Default)]
struct Table {
    open: HashMap<String, Arc<Session>>,
    closed: HashMap<String, Gone>,
    closed_order: VecDeque<String>,
}

impl Table {
    fn remember(&mut self, id: String, why: Gone, cap: usize) {
        if self.closed.insert(id.clone(), why).is_none() {
            self.closed_order.push_back(id);
        }
        while self.closed_order.len() > cap {
            if let Some(old) = self.closed_order.pop_front() {
                self.closed.remove(&old);
            }
        }
    }
}

/// All open episodes.
pub struct Sessions {
    limits: SessionLimits,
    table: Mutex<Table>,
    total_nodes: Arc<AtomicI64>,
}

/// A new episode's parameters.
pub struct NewSession {
    /// Its id (already validated).
    pub id: String,
    /// RNG seed.
    pub seed: u64,
    /// Default Act budget.
    pub default_budget_ms: u32,
    /// Planner settings.
    pub settings: PlannerConfig,
    /// Its search, built from the settings.
    pub search: EpisodeSearch,
    /// Its planner thread.
    pub placement: Placement,
    /// Its model.
    pub model: Arc<ServedModel>,
}

impl Sessions {
    /// An empty table.
    pub fn new(limits: SessionLimits) -> Self {
        Sessions {
            limits,
            table: Mutex::new(Table::default()),
            total_nodes: Arc::new(AtomicI64::new(0)),
        }
    }

    /// Open episodes.
    pub fn len(&self) -> usize {
        lock(&self.table).open.len()
    }

    /// Whether no episode is open.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Open episodes with an Act in flight (their search is out of the session).
    pub fn in_flight(&self) -> usize {
        lock(&self.table)
            .open
            .values()
            .filter(|s| s.idle_since().is_none())
            .count()
    }

    /// Nodes of all trees.
    pub fn total_nodes(&self) -> i64 {
        self.total_nodes.load(Ordering::Relaxed)
    }

    /// Opens an episode: ALREADY_EXISTS for an open id, RESOURCE_EXHAUSTED when full (after
    /// expiring idle episodes).
    pub fn open(&self, n: NewSession) -> Result<Arc<Session>, ServeError> {
        if lock(&self.table).open.contains_key(&n.id) {
            return Err(ServeError::AlreadyExists(n.id));
        }
        if self.len() >= self.limits.max_sessions {
            self.expire_idle();
        }
        let mut t = lock(&self.table);
        if t.open.contains_key(&n.id) {
            return Err(ServeError::AlreadyExists(n.id));
        }
        if t.open.len() >= self.limits.max_sessions {
            return Err(ServeError::Exhausted {
                field: "episode_id",
                message: format!("{} episodes are open (max_sessions)", t.open.len()),
            });
        }
        let s = Arc::new(Session {
            id: n.id.clone(),
            seed: n.seed,
            default_budget_ms: n.default_budget_ms,
            settings: n.settings,
            placement: n.placement,
            model: n.model,
            inner: Mutex::new(Inner {
                search: Some(n.search),
                decisions: 0,
                executed_next: 0,
                last_used: Instant::now(),
                nodes: 0,
                closed: false,
            }),
            total_nodes: self.total_nodes.clone(),
        });
        t.closed.remove(&n.id);
        t.open.insert(n.id, s.clone());
        metrics::gauge!(m::SESSIONS_ACTIVE).set(t.open.len() as f64);
        metrics::counter!(m::SESSIONS_STARTED).increment(1);
        Ok(s)
    }

    /// The open episode `id`, or NOT_FOUND with the reason.
    pub fn get(&self, id: &str) -> Result<Arc<Session>, ServeError> {
        let t = lock(&self.table);
        match t.open.get(id) {
            Some(s) => Ok(s.clone()),
            None => Err(ServeError::NotFound {
                id: id.to_string(),
                reason: t.closed.get(id).copied().unwrap_or(Gone::Unknown),
            }),
        }
    }

    /// Closes `id` (EndEpisode); returns its decision count. An Act in flight still answers.
    pub fn end(&self, id: &str) -> Result<u64, ServeError> {
        let s = self.close(id, Gone::Ended).ok_or_else(|| {
            let t = lock(&self.table);
            ServeError::NotFound {
                id: id.to_string(),
                reason: t.closed.get(id).copied().unwrap_or(Gone::Unknown),
            }
        })?;
        Ok(s.decisions())
    }

    fn close(&self, id: &str, why: Gone) -> Option<Arc<Session>> {
        let s = {
            let mut t = lock(&self.table);
            let s = t.open.remove(id)?;
            t.remember(id.to_string(), why, self.limits.remembered);
            metrics::gauge!(m::SESSIONS_ACTIVE).set(t.open.len() as f64);
            s
        };
        metrics::counter!(m::SESSIONS_CLOSED, "reason" => why.as_str()).increment(1);
        s.release_nodes();
        if why != Gone::Ended {
            tracing::info!(episode_id = %id, reason = why.as_str(), "episode closed");
        }
        Some(s)
    }

    /// Expires episodes idle for longer than the TTL; returns how many.
    pub fn expire_idle(&self) -> usize {
        let now = Instant::now();
        let ttl = self.limits.idle_ttl;
        let stale: Vec<String> = lock(&self.table)
            .open
            .values()
            .filter(|s| {
                s.idle_since()
                    .is_some_and(|t| now.saturating_duration_since(t) >= ttl)
            })
            .map(|s| s.id.clone())
            .collect();
        stale
            .iter()
            .filter(|id| self.close(id, Gone::Expired).is_some())
            .count()
    }

    /// Evicts least recently used idle episodes while all trees hold more than the global
    /// node budget; returns how many.
    pub fn enforce_node_budget(&self) -> usize {
        if self.total_nodes() as u64 <= self.limits.global_max_nodes {
            return 0;
        }
        let mut idle: Vec<(Instant, String, usize)> = lock(&self.table)
            .open
            .values()
            .filter_map(|s| s.idle_since().map(|t| (t, s.id.clone(), s.nodes())))
            .collect();
        idle.sort();
        let mut evicted = 0;
        for (_, id, _) in idle {
            if self.total_nodes() as u64 <= self.limits.global_max_nodes {
                break;
            }
            if self.close(&id, Gone::Evicted).is_some() {
                evicted += 1;
            }
        }
        evicted
    }
}
