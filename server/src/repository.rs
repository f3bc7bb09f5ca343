//! The served models: each by its name at one current version, on planner threads of its own
//! ([`ServedModel`]), and the model repository that supplies and reloads them.
//!
//! An episode holds its model's `Arc` from StartEpisode to its end, so a reload never moves it:
//! new episodes get the new version, open ones finish on theirs, and a replaced version's
//! planner threads stop when its last episode ends (the `Arc` drops its [`Executor`]).
//!
//! A **model repository** is a directory whose every subdirectory `NAME` (1..=128 characters of
//! `[A-Za-z0-9._-]`, not starting with `.`) is a model, served as `NAME`:
//!
//! ```text
//! repo/hopper-mod/manifest.json + weights       a checkpoint: version 1
//! repo/walker/1/manifest.json + weights          version folders: the highest number that
//! repo/walker/2/manifest.json + weights          holds a manifest.json is served (here 2)
//! ```
//!
//! A new version is written under a name that is not a number (`walker/.3.tmp`) and renamed to
//! its number when complete: the rename is atomic, so the server never reads half a version.
//! Every `repository_poll_s` the repository is scanned: a model whose served version differs
//! from the one found (a new number, or a rollback to a lower one after the highest was
//! removed) is loaded and warmed up on planner threads of its own while the old version goes on
//! serving, and it replaces the old one only once warm. A version that fails to load or warm up
//! is refused (an error log line and `lmap_model_loads_total{outcome="refused"}`) and the old
//! one keeps serving; it is tried again only if its manifest changes. A model whose directory
//! disappears takes no new episodes.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use std::time::{Duration, SystemTime};

use crate::config::ExecutorConfig;
use crate::error::ServeError;
use crate::executor::{ExecState, Executor};
use crate::metrics as m;
use crate::server::{Backend, PlannerDefaults, ServerError};
use crate::service::{ModelIdentity, ObsNormalizer};
use lmap_planner::{Clock, ModelSpec, PlannerConfig, SystemClock};

/// The longest model name.
pub const MAX_MODEL_NAME_LEN: usize = 128;

/// One version of one model, with its own planner threads.
pub struct ServedModel {
    /// Its name (the repository folder's, or the checkpoint directory's).
    pub name: String,
    /// Its version ("1" for a single checkpoint).
    pub version: String,
    /// Model sizes.
    pub spec: ModelSpec,
    /// For `GetModelInfo`.
    pub identity: ModelIdentity,
    /// Raw → normalized observations (None: observations are used as they are).
    pub normalizer: Option<ObsNormalizer>,
    /// The planner settings its episodes get over the server's unless they override them.
    pub planner_defaults: PlannerDefaults,
    /// Its planner threads.
    pub executor: Executor,
}

impl std::fmt::Debug for ServedModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServedModel")
            .field("name", &self.name)
            .field("version", &self.version)
            .finish()
    }
}

impl ServedModel {
    /// Starts the planner threads of `backend` (they warm up in the background: see
    /// [`ServedModel::ready`]).
    pub fn start(
        name: &str,
        version: &str,
        backend: Backend,
        cfg: &ExecutorConfig,
    ) -> Arc<ServedModel> {
        Self::start_with_clock(name, version, backend, cfg, Arc::new(SystemClock))
    }

    /// As [`ServedModel::start`], the planner threads reading time from `clock`.
    pub fn start_with_clock(
        name: &str,
        version: &str,
        backend: Backend,
        cfg: &ExecutorConfig,
        clock: Arc<dyn Clock>,
    ) -> Arc<ServedModel> {
        let executor =
            Executor::start_model(name, backend.factory, backend.spec, cfg.clone(), clock);
        Arc::new(ServedModel {
            name: name.to_string(),
            version: version.to_string(),
            spec: backend.spec,
            identity: backend.identity,
            normalizer: backend.normalizer,
            planner_defaults: backend.planner_defaults,
            executor,
        })
    }

    /// A model whose planner threads never run (the fuzz targets check validation with it).
    pub(crate) fn stopped(
        name: &str,
        spec: ModelSpec,
        identity: ModelIdentity,
        normalizer: Option<ObsNormalizer>,
    ) -> Arc<ServedModel> {
        Arc::new(ServedModel {
            name: name.to_string(),
            version: "1".into(),
            spec,
            identity,
            normalizer,
            planner_defaults: PlannerDefaults::new(),
            executor: Executor::stopped(),
        })
    }

    /// The planner settings of its episodes before their overrides: the server's, with the
    /// model's defaults over them.
    pub fn planner(&self, server: &PlannerConfig) -> PlannerConfig {
        // Loading the manifest refused unknown keys and values that do not parse
        // (`Manifest::validate`), all that an overlay can fail on whatever its base: this never
        // falls back.
        server
            .overlay(&self.planner_defaults)
            .unwrap_or_else(|_| server.clone())
    }

    /// Waits until every planner thread is warm (Ready) or one failed.
    pub async fn ready(&self) -> ExecState {
        let mut rx = self.executor.state();
        loop {
            let s = rx.borrow().clone();
            if s != ExecState::Starting {
                return s;
            }
            if rx.changed().await.is_err() {
                return rx.borrow().clone();
            }
        }
    }

    fn publish(&self, serving: bool) {
        let v = if serving { 1.0 } else { 0.0 };
        metrics::gauge!(m::MODEL_INFO, "model" => self.name.clone(), "version" => self.version.clone(), "digest" => self.identity.digest.clone()).set(v);
        metrics::gauge!(m::BUILD_INFO, "version" => env!("CARGO_PKG_VERSION"), "model_digest" => self.identity.digest.clone()).set(v);
    }
}

impl Drop for ServedModel {
    fn drop(&mut self) {
        tracing::info!(model = %self.name, version = %self.version, "model version unloaded");
    }
}

/// Checks a model name (StartEpisode's and GetModelInfo's `model`, a repository folder's name).
pub fn validate_model_name(name: &str) -> Result<(), String> {
    if name.is_empty() || name.len() > MAX_MODEL_NAME_LEN {
        return Err(format!(
            "must be 1..{MAX_MODEL_NAME_LEN} characters, got {}",
            name.len()
        ));
    }
    if name.starts_with('.') {
        return Err("must not start with '.'".into());
    }
    if let Some(c) = name
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-')))
    {
        return Err(format!("character {c:?} is not one of [A-Za-z0-9._-]"));
    }
    Ok(())
}

fn read<T>(l: &RwLock<T>) -> std::sync::RwLockReadGuard<'_, T> {
    l.read().unwrap_or_else(|e| e.into_inner())
}

fn write<T>(l: &RwLock<T>) -> std::sync::RwLockWriteGuard<'_, T> {
    l.write().unwrap_or_else(|e| e.into_inner())
}

/// The models that take new episodes, by name.
#[derive(Default)]
pub struct Models {
    served: RwLock<BTreeMap<String, Arc<ServedModel>>>,
}

impl Models {
    /// The given models (names must differ; a later one replaces an earlier one).
    pub fn new(models: Vec<Arc<ServedModel>>) -> Models {
        let m = Models::default();
        for model in models {
            m.put(model);
        }
        m
    }

    /// The model named `name` (empty: the only one served). INVALID_ARGUMENT `model` for a
    /// malformed name or an empty one while several are served; NOT_FOUND for an unknown one.
    pub fn get(&self, name: &str) -> Result<Arc<ServedModel>, ServeError> {
        let served = read(&self.served);
        if name.is_empty() {
            let mut all = served.values();
            return match (all.next(), served.len()) {
                (Some(only), 1) => Ok(only.clone()),
                (None, _) => Err(ServeError::Unavailable("no model is served".into())),
                (_, n) => Err(ServeError::invalid(
                    "model",
                    format!(
                        "{n} models are served; name one of: {}",
                        served.keys().cloned().collect::<Vec<_>>().join(", ")
                    ),
                )),
            };
        }
        validate_model_name(name).map_err(|e| ServeError::invalid("model", e))?;
        served
            .get(name)
            .cloned()
            .ok_or_else(|| ServeError::NoSuchModel {
                name: name.to_string(),
                served: served.keys().cloned().collect(),
            })
    }

    /// Every served model, by name.
    pub fn all(&self) -> Vec<Arc<ServedModel>> {
        read(&self.served).values().cloned().collect()
    }

    /// The served version of `name`.
    pub fn version_of(&self, name: &str) -> Option<String> {
        read(&self.served).get(name).map(|m| m.version.clone())
    }

    /// Serves `model` to new episodes; returns the version it replaces.
    pub fn put(&self, model: Arc<ServedModel>) -> Option<Arc<ServedModel>> {
        model.publish(true);
        let old = write(&self.served).insert(model.name.clone(), model);
        if let Some(o) = &old {
            o.publish(false);
        }
        old
    }

    /// Takes `name` out of service for new episodes.
    pub fn remove(&self, name: &str) -> Option<Arc<ServedModel>> {
        let old = write(&self.served).remove(name);
        if let Some(o) = &old {
            o.publish(false);
        }
        old
    }

    /// Stops every served model's planner threads after their queued jobs.
    pub fn shutdown(&self) {
        for model in self.all() {
            model.executor.shutdown();
        }
    }
}

/// A model found in a repository: its name, version and checkpoint directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Found {
    /// The folder's name.
    pub name: String,
    /// The version folder's number, or "1" for a folder that is a checkpoint itself.
    pub version: String,
    /// The checkpoint directory.
    pub dir: PathBuf,
}

/// The models of the repository at `root`, by name. Folders that hold no checkpoint (yet), or
/// whose names are not model names, are passed over (logged once per scan at debug level).
pub fn scan(root: &Path) -> std::io::Result<Vec<Found>> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(root)? {
        let entry = entry?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let dir = entry.path();
        if !dir.is_dir() || name.starts_with('.') {
            continue;
        }
        if let Err(why) = validate_model_name(&name) {
            tracing::debug!(folder = %dir.display(), "not a model name ({why}); passed over");
            continue;
        }
        if let Some((version, dir)) = latest_version(&dir) {
            found.push(Found { name, version, dir });
        }
    }
    found.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(found)
}

/// The highest numbered version folder of a model folder that holds a manifest.json, else the
/// folder itself as version 1 if it is a checkpoint.
fn latest_version(dir: &Path) -> Option<(String, PathBuf)> {
    let numbered = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let n: u64 = name
                .parse()
                .ok()
                .filter(|_| name.bytes().all(|b| b.is_ascii_digit()))?;
            let path = e.path();
            path.join("manifest.json").is_file().then_some((n, path))
        })
        .max_by_key(|(n, _)| *n);
    match numbered {
        Some((n, path)) => Some((n.to_string(), path)),
        None if dir.join("manifest.json").is_file() => Some(("1".into(), dir.to_path_buf())),
        None => None,
    }
}

/// Loads a found model and starts its planner threads (blocking: reads and packs the weights).
pub fn load(found: &Found, cfg: &ExecutorConfig) -> Result<Arc<ServedModel>, ServerError> {
    let backend = Backend::load(&found.dir, &found.name, cfg)?;
    Ok(ServedModel::start(
        &found.name,
        &found.version,
        backend,
        cfg,
    ))
}

/// Loads every model of the repository at `root` and waits until each is warm; any failure is
/// an error naming the model (a server does not start with part of its repository).
pub async fn load_all(
    root: &Path,
    cfg: &ExecutorConfig,
) -> Result<Vec<Arc<ServedModel>>, ServerError> {
    let repo_err = |message: String| ServerError::Checkpoint {
        path: root.display().to_string(),
        message,
    };
    let found = scan(root).map_err(|e| repo_err(format!("cannot read the repository: {e}")))?;
    if found.is_empty() {
        return Err(repo_err(
            "holds no model (a folder per model: a checkpoint, or numbered version folders)".into(),
        ));
    }
    let mut models = Vec::with_capacity(found.len());
    for f in found {
        let cfg2 = cfg.clone();
        let f2 = f.clone();
        let model = tokio::task::spawn_blocking(move || load(&f2, &cfg2))
            .await
            .map_err(|e| repo_err(format!("loading {}: {e}", f.name)))??;
        log_loaded(&model, &f);
        models.push(model);
    }
    Ok(models)
}

fn log_loaded(model: &ServedModel, f: &Found) {
    tracing::info!(
        model = %f.name,
        version = %f.version,
        dir = %f.dir.display(),
        env_id = %model.identity.env_id,
        digest = %model.identity.digest,
        obs_dim = model.spec.obs_dim,
        act_dim = model.spec.act_dim,
        precision = %model.identity.precision,
        "model loaded"
    );
}

fn manifest_mtime(dir: &Path) -> Option<SystemTime> {
    std::fs::metadata(dir.join("manifest.json"))
        .and_then(|m| m.modified())
        .ok()
}

/// Rescans the repository at `root` every `every` and reloads what changed (see the module
/// docs); runs until the task is dropped.
pub async fn watch(models: Arc<Models>, root: PathBuf, every: Duration, cfg: ExecutorConfig) {
    // Versions refused, by model, with their manifest's time: tried again only if it changes.
    let mut refused: HashMap<String, (String, Option<SystemTime>)> = HashMap::new();
    let mut unreadable = false;
    let mut t = tokio::time::interval(every);
    t.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    t.tick().await;
    loop {
        t.tick().await;
        let r = root.clone();
        let found = match tokio::task::spawn_blocking(move || scan(&r)).await {
            Ok(Ok(f)) => {
                unreadable = false;
                f
            }
            Ok(Err(e)) => {
                if !unreadable {
                    tracing::warn!(repository = %root.display(), error = %e, "cannot read the model repository; serving what is loaded");
                }
                unreadable = true;
                continue;
            }
            Err(_) => continue,
        };
        for f in &found {
            if models.version_of(&f.name).as_deref() == Some(f.version.as_str()) {
                continue;
            }
            let stamp = (f.version.clone(), manifest_mtime(&f.dir));
            if refused.get(&f.name) == Some(&stamp) {
                continue;
            }
            match reload(&models, f, &cfg).await {
                Ok(()) => {
                    refused.remove(&f.name);
                }
                Err(why) => {
                    tracing::error!(model = %f.name, version = %f.version, dir = %f.dir.display(), error = %why, "model version refused; the served version goes on serving");
                    metrics::counter!(m::MODEL_LOADS, "model" => f.name.clone(), "outcome" => "refused").increment(1);
                    refused.insert(f.name.clone(), stamp);
                }
            }
        }
        for model in models.all() {
            if !found.iter().any(|f| f.name == model.name) {
                models.remove(&model.name);
                tracing::warn!(model = %model.name, version = %model.version, "model folder gone from the repository: no new episodes; open ones finish on it");
            }
        }
    }
}

/// Loads and warms up `f`, then serves it in place of the version served now.
async fn reload(models: &Models, f: &Found, cfg: &ExecutorConfig) -> Result<(), String> {
    let (f2, cfg2) = (f.clone(), cfg.clone());
    let model = tokio::task::spawn_blocking(move || load(&f2, &cfg2))
        .await
        .map_err(|e| format!("the load panicked: {e}"))?
        .map_err(|e| e.to_string())?;
    match model.ready().await {
        ExecState::Ready => {}
        ExecState::Failed(why) => return Err(format!("warm-up failed: {why}")),
        ExecState::Starting => return Err("its planner threads stopped".into()),
    }
    log_loaded(&model, f);
    metrics::counter!(m::MODEL_LOADS, "model" => f.name.clone(), "outcome" => "loaded")
        .increment(1);
    let old = models.put(model);
    if let Some(old) = old {
        tracing::info!(model = %f.name, from = %old.version, to = %f.version, "model reloaded: new episodes get the new version; open ones finish on theirs");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checkpoint(dir: &Path) {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join("manifest.json"), "{}").unwrap();
    }

    #[test]
    fn a_scan_finds_checkpoints_and_the_highest_complete_version_folder() {
        let root = tempfile::tempdir().unwrap();
        let r = root.path();
        checkpoint(&r.join("plain"));
        checkpoint(&r.join("versioned/1"));
        checkpoint(&r.join("versioned/10"));
        checkpoint(&r.join("versioned/9"));
        // Incomplete or hidden versions and folders that are not models are passed over.
        std::fs::create_dir_all(r.join("versioned/11")).unwrap();
        checkpoint(&r.join("versioned/.12.tmp"));
        checkpoint(&r.join(".hidden"));
        checkpoint(&r.join("bad name"));
        std::fs::create_dir_all(r.join("empty")).unwrap();
        std::fs::write(r.join("file.txt"), "").unwrap();
        let found = scan(r).unwrap();
        assert_eq!(
            found,
            vec![
                Found {
                    name: "plain".into(),
                    version: "1".into(),
                    dir: r.join("plain"),
                },
                Found {
                    name: "versioned".into(),
                    version: "10".into(),
                    dir: r.join("versioned/10"),
                },
            ]
        );
    }

    #[test]
    fn model_names_are_checked_and_name_what_is_wrong() {
        assert!(validate_model_name("hopper-mod.v2_1").is_ok());
        assert!(validate_model_name("").unwrap_err().contains("1..128"));
        assert!(validate_model_name(&"a".repeat(129))
            .unwrap_err()
            .contains("got 129"));
        assert!(validate_model_name(".x").unwrap_err().contains("'.'"));
        assert!(validate_model_name("a/b").unwrap_err().contains("'/'"));
    }
}
