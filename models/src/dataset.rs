//! D4RL-format datasets and the L-MAP token windows made from them (ALGORITHM §1).
//!
//! A file holds flat arrays over N steps, episodes concatenated in time order: `observations`
//! [N, O], `actions` [N, A], `rewards` [N], `terminals` [N], optional `timeouts` [N] and
//! `next_observations` [N, O]. Reading validates every array (presence, shape, finiteness) and
//! names the key of the first problem.

use std::path::Path;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use sha2::{Digest, Sha256};

use hdf5::dataset::Layout;
use hdf5::types::TypeDescriptor;

use crate::config::{EnvConfig, TokenShape};
use crate::ModelError;

/// Added to every standard deviation, so that a constant column does not divide by zero.
pub const STD_EPSILON: f32 = 1e-6;

/// One dataset in memory, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct RawDataset {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// [N, obs_dim]
    pub observations: Vec<f32>,
    /// [N, act_dim]
    pub actions: Vec<f32>,
    /// [N]
    pub rewards: Vec<f32>,
    /// [N] true termination (the episode ended in a terminal state).
    pub terminals: Vec<bool>,
    /// [N] the episode was cut here without reaching a terminal state.
    pub timeouts: Vec<bool>,
}

impl RawDataset {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Checks shapes and finiteness, naming the key of the first problem.
    pub fn validate(&self) -> Result<(), ModelError> {
        let n = self.len();
        if n == 0 {
            return Err(ModelError::Dataset(
                "rewards: the dataset has no steps".into(),
            ));
        }
        let expect = |key: &str, len: usize, want: usize| {
            if len != want {
                Err(ModelError::Dataset(format!(
                    "{key}: length {len}, expected {want} (N = {n} steps)"
                )))
            } else {
                Ok(())
            }
        };
        expect("observations", self.observations.len(), n * self.obs_dim)?;
        expect("actions", self.actions.len(), n * self.act_dim)?;
        expect("terminals", self.terminals.len(), n)?;
        expect("timeouts", self.timeouts.len(), n)?;
        for (key, values, width) in [
            ("observations", &self.observations, self.obs_dim),
            ("actions", &self.actions, self.act_dim),
            ("rewards", &self.rewards, 1),
        ] {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(ModelError::Dataset(format!(
                    "{key}: non-finite value {} at step {}",
                    values[i],
                    i / width
                )));
            }
        }
        Ok(())
    }

    /// Marks a time-out every `every` steps since the last episode boundary, for files that
    /// carry no `timeouts` (1R2R pickles, D4RL v0).
    pub fn synthesize_timeouts(terminals: &[bool], every: usize) -> Vec<bool> {
        let mut out = vec![false; terminals.len()];
        let mut run = 0;
        for (i, &t) in terminals.iter().enumerate() {
            run += 1;
            if t {
                run = 0;
            } else if run == every {
                out[i] = true;
                run = 0;
            }
        }
        out
    }

    /// Trajectories as half-open step ranges: a new one starts after every terminal or time-out.
    /// The last trajectory may end without either flag (the file stops mid-episode).
    pub fn trajectories(&self) -> Vec<std::ops::Range<usize>> {
        let mut out = Vec::new();
        let mut start = 0;
        for i in 0..self.len() {
            if self.terminals[i] || self.timeouts[i] {
                out.push(start..i + 1);
                start = i + 1;
            }
        }
        if start < self.len() {
            out.push(start..self.len());
        }
        out
    }

    pub fn read_hdf5(path: &Path, synthesize_timeouts_every: usize) -> Result<Self, ModelError> {
        let file = hdf5::File::open(path).map_err(|e| {
            ModelError::Dataset(format!("{}: cannot open as HDF5: {e}", path.display()))
        })?;
        let dataset = |key: &str| {
            file.dataset(key).map_err(|_| {
                // A group (or another object) under a key that must be an array.
                let what = if file.link_exists(key) {
                    "not a dataset in"
                } else {
                    "missing from"
                };
                ModelError::Dataset(format!("{key}: {what} {}", path.display()))
            })
        };
        // What a dataset's header claims is checked before libhdf5 reads its values: a corrupt
        // header makes libhdf5 allocate (or copy) whatever it claims.
        let file_bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
        let readable = |key: &str, ds: &hdf5::Dataset, flags: bool| {
            let fail = |why: String| Err(ModelError::Dataset(format!("{key}: {why}")));
            // Numbers (and h5py's bool enum for flags) only: a float or integer type of any
            // other size (e.g. a 4 GB "float") sizes libhdf5's conversion buffer.
            // The size first: the hdf5 crate's `to_descriptor` copies each enum member's value
            // (the enum's size in bytes) into a u64, so a corrupt enum wider than 8 bytes
            // overwrites its stack (a segmentation fault in H5Tget_member_value).
            let dtype = ds
                .dtype()
                .map_err(|e| ModelError::Dataset(format!("{key}: an unreadable datatype ({e})")))?;
            if dtype.size() > 8 {
                return fail(format!(
                    "a datatype of {}-byte values is not a number",
                    dtype.size()
                ));
            }
            let kind = dtype.to_descriptor();
            let element = match kind {
                Ok(TypeDescriptor::Integer(s) | TypeDescriptor::Unsigned(s)) => s as u64,
                Ok(TypeDescriptor::Float(s)) => s as u64,
                Ok(TypeDescriptor::Boolean) if flags => 1,
                Ok(other) => return fail(format!("datatype {other} is not a number")),
                Err(e) => return fail(format!("an unreadable datatype ({e})")),
            };
            // Unwritten chunks read as fill values, so a tiny file can claim terabytes; refuse
            // shapes whose values could not come from this file even compressed 1024×.
            let values = ds
                .shape()
                .iter()
                .try_fold(1u64, |n, &d| n.checked_mul(d as u64));
            let limit = file_bytes.saturating_mul(1024).saturating_add(64 << 20);
            let needed = match values.and_then(|n| n.checked_mul(element.max(4))) {
                Some(b) if b <= limit => values.unwrap_or(0) * element,
                _ => {
                    return fail(format!(
                        "shape {:?} claims more values than a {file_bytes}-byte file can hold",
                        ds.shape()
                    ))
                }
            };
            // A compact dataset's values live in its header, and libhdf5 (1.10) copies as many
            // bytes as the dataspace needs out of a buffer of the size the layout message
            // records: a larger dataspace reads past it (a segmentation fault). Contiguous
            // storage recorded smaller than the shape needs is read past its end as well (other
            // objects' bytes; libhdf5 keeps the read within the superblock's end of file, and
            // the end check below only restates that). External files and virtual datasets
            // would read other files: D4RL files have neither.
            let dcpl = ds
                .create_plist()
                .map_err(|e| ModelError::Dataset(format!("{key}: unreadable layout ({e})")))?;
            if !dcpl.external().is_empty() {
                return fail("stored in external files, which are not read".into());
            }
            let stored = ds.storage_size();
            match dcpl.layout() {
                Layout::Compact if stored != needed => fail(format!(
                    "compact storage of {stored} bytes, but shape {:?} needs {needed}",
                    ds.shape()
                )),
                Layout::Contiguous => match ds.offset() {
                    Some(at) if stored < needed => fail(format!(
                        "contiguous storage of {stored} bytes at {at}, but shape {:?} needs \
                         {needed}",
                        ds.shape()
                    )),
                    Some(at) if at.checked_add(needed).is_none_or(|end| end > file_bytes) => {
                        fail(format!(
                            "contiguous storage of {needed} bytes at {at} lies beyond the end \
                             of the {file_bytes}-byte file"
                        ))
                    }
                    _ => Ok(()),
                },
                Layout::Compact | Layout::Chunked => Ok(()),
                #[allow(unreachable_patterns)]
                _ => fail("a virtual dataset, which is not read".into()),
            }
        };
        let floats =
            |key: &str, want_rank: &[usize]| -> Result<(Vec<f32>, Vec<usize>), ModelError> {
                let ds = dataset(key)?;
                readable(key, &ds, false)?;
                let shape = ds.shape();
                if !want_rank.contains(&shape.len()) {
                    return Err(ModelError::Dataset(format!(
                        "{key}: shape {shape:?} has the wrong rank"
                    )));
                }
                let values = ds.read_raw::<f32>().map_err(|e| {
                    ModelError::Dataset(format!("{key}: cannot read as numbers: {e}"))
                })?;
                Ok((values, shape))
            };
        let flags = |key: &str| -> Result<Vec<bool>, ModelError> {
            let ds = dataset(key)?;
            readable(key, &ds, true)?;
            let is_bool = matches!(
                ds.dtype().and_then(|t| t.to_descriptor()),
                Ok(hdf5::types::TypeDescriptor::Boolean)
            );
            if is_bool {
                ds.read_raw::<bool>()
                    .map_err(|e| ModelError::Dataset(format!("{key}: cannot read flags: {e}")))
            } else {
                let values = ds
                    .read_raw::<f32>()
                    .map_err(|e| ModelError::Dataset(format!("{key}: cannot read flags: {e}")))?;
                Ok(values.iter().map(|&v| v != 0.0).collect())
            }
        };

        let (observations, obs_shape) = floats("observations", &[2])?;
        let (actions, act_shape) = floats("actions", &[2])?;
        // Rewards and flags may be stored as [N] or [N, 1].
        let (rewards, rew_shape) = floats("rewards", &[1, 2])?;
        if rew_shape.len() == 2 && rew_shape[1] != 1 {
            return Err(ModelError::Dataset(format!(
                "rewards: shape {rew_shape:?}, expected [N] or [N, 1]"
            )));
        }
        let n = obs_shape[0];
        let terminals = flags("terminals")?;
        let timeouts = if file.link_exists("timeouts") {
            flags("timeouts")?
        } else {
            Self::synthesize_timeouts(&terminals, synthesize_timeouts_every)
        };
        for (key, len) in [
            ("actions", act_shape[0]),
            ("rewards", rewards.len()),
            ("terminals", terminals.len()),
            ("timeouts", timeouts.len()),
        ] {
            if len != n {
                return Err(ModelError::Dataset(format!(
                    "{key}: {len} steps but observations has {n} (inconsistent lengths)"
                )));
            }
        }
        if file.link_exists("next_observations") {
            let (_, next_shape) = floats("next_observations", &[2])?;
            if next_shape != obs_shape {
                return Err(ModelError::Dataset(format!(
                    "next_observations: shape {next_shape:?} differs from observations {obs_shape:?}"
                )));
            }
        }
        let data = Self {
            obs_dim: obs_shape[1],
            act_dim: act_shape[1],
            observations,
            actions,
            rewards,
            terminals,
            timeouts,
        };
        data.validate()?;
        Ok(data)
    }

    /// Writes the D4RL layout (used by tests and by `lmap-train synth`).
    pub fn write_hdf5(&self, path: &Path) -> Result<(), ModelError> {
        self.validate()?;
        let err =
            |e: hdf5::Error| ModelError::Dataset(format!("{}: cannot write: {e}", path.display()));
        let file = hdf5::File::create(path).map_err(err)?;
        let n = self.len();
        let write2 = |key: &str, values: &[f32], width: usize| -> Result<(), ModelError> {
            file.new_dataset::<f32>()
                .shape([n, width])
                .create(key)
                .and_then(|ds| ds.write_raw(values))
                .map_err(err)
        };
        write2("observations", &self.observations, self.obs_dim)?;
        write2("actions", &self.actions, self.act_dim)?;
        let mut next = self.observations.clone();
        for t in self.trajectories() {
            // The last step of a trajectory has no successor in the file; repeat its observation.
            let o = self.obs_dim;
            for i in t.clone() {
                let src = if i + 1 < t.end { i + 1 } else { i };
                next[i * o..(i + 1) * o]
                    .copy_from_slice(&self.observations[src * o..(src + 1) * o]);
            }
        }
        write2("next_observations", &next, self.obs_dim)?;
        file.new_dataset::<f32>()
            .shape([n])
            .create("rewards")
            .and_then(|d| d.write_raw(&self.rewards))
            .map_err(err)?;
        file.new_dataset::<bool>()
            .shape([n])
            .create("terminals")
            .and_then(|d| d.write_raw(&self.terminals))
            .map_err(err)?;
        file.new_dataset::<bool>()
            .shape([n])
            .create("timeouts")
            .and_then(|d| d.write_raw(&self.timeouts))
            .map_err(err)?;
        Ok(())
    }
}

/// SHA-256 of a file's bytes, recorded in checkpoint manifests as the dataset's identity.
pub fn file_digest(path: &Path) -> Result<String, ModelError> {
    let bytes =
        std::fs::read(path).map_err(|e| ModelError::Io(format!("{}: {e}", path.display())))?;
    Ok(format!("sha256:{:x}", Sha256::digest(&bytes)))
}

/// Per-dimension z-scoring statistics (each std has [`STD_EPSILON`] added).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Normalizer {
    /// [obs_dim]
    pub obs_mean: Vec<f32>,
    /// [obs_dim]
    pub obs_std: Vec<f32>,
    /// [act_dim]
    pub act_mean: Vec<f32>,
    /// [act_dim]
    pub act_std: Vec<f32>,
    pub return_mean: f32,
    pub return_std: f32,
}

fn mean_std(
    values: &[f32],
    width: usize,
    rows: impl Iterator<Item = usize> + Clone,
) -> (Vec<f32>, Vec<f32>) {
    let mut mean = vec![0f64; width];
    let mut count = 0usize;
    for r in rows.clone() {
        for d in 0..width {
            mean[d] += values[r * width + d] as f64;
        }
        count += 1;
    }
    let count = count.max(1) as f64;
    mean.iter_mut().for_each(|m| *m /= count);
    let mut var = vec![0f64; width];
    for r in rows {
        for d in 0..width {
            let x = values[r * width + d] as f64 - mean[d];
            var[d] += x * x;
        }
    }
    let std = var
        .iter()
        .map(|v| ((v / count).sqrt() as f32) + STD_EPSILON)
        .collect();
    (mean.iter().map(|&m| m as f32).collect(), std)
}

impl Normalizer {
    pub fn validate(&self, obs_dim: usize, act_dim: usize) -> Result<(), ModelError> {
        for (field, v, want) in [
            ("normalization.obs_mean", &self.obs_mean, obs_dim),
            ("normalization.obs_std", &self.obs_std, obs_dim),
            ("normalization.act_mean", &self.act_mean, act_dim),
            ("normalization.act_std", &self.act_std, act_dim),
        ] {
            if v.len() != want {
                return Err(ModelError::Checkpoint(format!(
                    "{field}: length {}, expected {want}",
                    v.len()
                )));
            }
            if v.iter().any(|x| !x.is_finite()) {
                return Err(ModelError::Checkpoint(format!(
                    "{field}: contains a non-finite value"
                )));
            }
        }
        for (field, v) in [
            ("normalization.obs_std", &self.obs_std),
            ("normalization.act_std", &self.act_std),
        ] {
            if v.iter().any(|&x| x <= 0.0) {
                return Err(ModelError::Checkpoint(format!(
                    "{field}: every std must be positive"
                )));
            }
        }
        if !(self.return_mean.is_finite() && self.return_std.is_finite() && self.return_std > 0.0) {
            return Err(ModelError::Checkpoint(
                "normalization.return_std: must be finite and positive".into(),
            ));
        }
        Ok(())
    }
    pub fn normalize_obs(&self, obs: &[f32]) -> Vec<f32> {
        let o = self.obs_mean.len();
        obs.iter()
            .enumerate()
            .map(|(i, &x)| (x - self.obs_mean[i % o]) / self.obs_std[i % o])
            .collect()
    }
    pub fn denormalize_obs(&self, obs: &[f32]) -> Vec<f32> {
        let o = self.obs_mean.len();
        obs.iter()
            .enumerate()
            .map(|(i, &x)| x * self.obs_std[i % o] + self.obs_mean[i % o])
            .collect()
    }
    /// Actions laid out as repeated [act_dim] groups (a macro, or a batch of them).
    pub fn denormalize_actions(&self, actions: &[f32]) -> Vec<f32> {
        let a = self.act_mean.len();
        actions
            .iter()
            .enumerate()
            .map(|(i, &x)| x * self.act_std[i % a] + self.act_mean[i % a])
            .collect()
    }
    pub fn denormalize_return(&self, r: f32) -> f32 {
        r * self.return_std + self.return_mean
    }
}

/// The dataset cut into L-MAP tokens: per-step normalized rows, and the window starts.
///
/// Each trajectory is stored followed by T·L padding rows, so that a window gathers T tokens
/// of L steps without crossing into the next trajectory.
#[derive(Debug, Clone)]
pub struct TokenDataset {
    pub shape: TokenShape,
    pub normalizer: Normalizer,
    /// [rows, 1 + obs_dim + act_dim]: normalized `[R, s, a]` per step (padding rows are 0).
    rows: Vec<f32>,
    /// [rows] true where the row is a real step.
    valid: Vec<bool>,
    /// Row index of every window start (stride 1 over every real step).
    starts: Vec<usize>,
    /// The windows of each trajectory, in file order (contiguous: window `w` starts at step `w`
    /// of the file).
    trajectory_windows: Vec<std::ops::Range<usize>>,
}

/// A dataset's windows split by whole trajectories into training and validation windows.
#[derive(Debug, Clone, PartialEq)]
pub struct Split {
    /// Windows that training batches are drawn from, ascending.
    pub train: Vec<usize>,
    /// Windows of the held-out trajectories, ascending (empty when nothing is held out).
    pub validation: Vec<usize>,
    /// Indices (file order) of the held-out trajectories, ascending.
    pub validation_trajectories: Vec<usize>,
    pub total_trajectories: usize,
}

/// Discounted returns-to-go of each trajectory of raw rewards, after the terminal penalty.
/// R_t = Σ_k γ^k r_{t+k}, includes r_t, truncated at the trajectory end (no bootstrap).
pub fn returns_to_go(data: &RawDataset, env: &EnvConfig) -> Vec<f32> {
    let mut out = vec![0f32; data.len()];
    for traj in data.trajectories() {
        let mut acc = 0f64;
        for i in traj.rev() {
            let r = match env.termination_penalty {
                Some(p) if data.terminals[i] => p,
                _ => data.rewards[i],
            };
            acc = r as f64 + env.discount as f64 * acc;
            out[i] = acc as f32;
        }
    }
    out
}

impl TokenDataset {
    pub fn new(data: &RawDataset, env: &EnvConfig) -> Result<Self, ModelError> {
        data.validate()?;
        env.validate()?;
        let trajectories = data.trajectories();
        if let Some(t) = trajectories.iter().find(|t| t.len() > env.max_path_length) {
            return Err(ModelError::Dataset(format!(
                "timeouts: a trajectory of {} steps (from step {}) exceeds max_path_length {}",
                t.len(),
                t.start,
                env.max_path_length
            )));
        }
        let (o, a) = (data.obs_dim, data.act_dim);
        let rtg = returns_to_go(data, env);
        let all = 0..data.len();
        let (obs_mean, obs_std) = mean_std(&data.observations, o, all.clone());
        let (act_mean, act_std) = mean_std(&data.actions, a, all.clone());
        let (ret_mean, ret_std) = mean_std(&rtg, 1, all);
        let normalizer = Normalizer {
            obs_mean,
            obs_std,
            act_mean,
            act_std,
            return_mean: ret_mean[0],
            return_std: ret_std[0],
        };
        let shape = TokenShape {
            obs_dim: o,
            act_dim: a,
            macro_len: env.macro_len,
            tokens_per_window: env.tokens_per_window,
        };
        let pad = env.tokens_per_window * env.macro_len;
        let width = 1 + o + a;
        let mut rows = Vec::with_capacity((data.len() + pad * trajectories.len()) * width);
        let mut valid = Vec::new();
        let mut starts = Vec::with_capacity(data.len());
        let mut trajectory_windows = Vec::with_capacity(trajectories.len());
        for traj in trajectories {
            trajectory_windows.push(starts.len()..starts.len() + traj.len());
            for i in traj {
                starts.push(valid.len());
                valid.push(true);
                let row = rows.len();
                rows.push((rtg[i] - normalizer.return_mean) / normalizer.return_std);
                rows.extend(normalizer.normalize_obs(&data.observations[i * o..(i + 1) * o]));
                rows.extend(
                    data.actions[i * a..(i + 1) * a]
                        .iter()
                        .enumerate()
                        .map(|(d, &x)| (x - normalizer.act_mean[d]) / normalizer.act_std[d]),
                );
                // Finite values can still leave f32's range once normalized (x − mean of two
                // values near ±f32::MAX), and returns-to-go can sum past it: a token with Inf
                // or NaN would poison training. Name the key and the step.
                if let Some(c) = rows[row..].iter().position(|v| !v.is_finite()) {
                    let (key, what) = match c {
                        0 => ("rewards", "the discounted return-to-go"),
                        c if c <= o => ("observations", "the value"),
                        _ => ("actions", "the value"),
                    };
                    return Err(ModelError::Dataset(format!(
                        "{key}: {what} at step {i} is not finite once normalized (beyond the \
                         range of f32)"
                    )));
                }
            }
            rows.extend(std::iter::repeat_n(0.0, pad * width));
            valid.extend(std::iter::repeat_n(false, pad));
        }
        Ok(Self {
            shape,
            normalizer,
            rows,
            valid,
            starts,
            trajectory_windows,
        })
    }

    /// The windows of each trajectory (file order).
    pub fn trajectory_windows(&self) -> &[std::ops::Range<usize>] {
        &self.trajectory_windows
    }

    /// Holds out whole trajectories for validation: a shuffle seeded by `seed` picks
    /// round(`fraction` × trajectories) of them, at least one when `fraction` > 0 and never all.
    /// `fraction` = 0 holds out nothing. A window never straddles two trajectories, so no
    /// validation step is ever seen in training.
    pub fn split(&self, fraction: f64, seed: u64) -> Result<Split, ModelError> {
        if !(fraction.is_finite() && (0.0..1.0).contains(&fraction)) {
            return Err(ModelError::Config(format!(
                "val_fraction: {fraction}, expected a number in [0, 1)"
            )));
        }
        let n = self.trajectory_windows.len();
        let mut held: Vec<usize> = Vec::new();
        if fraction > 0.0 {
            if n < 2 {
                return Err(ModelError::Dataset(format!(
                    "val_fraction: the dataset has {n} trajectory, none to spare for validation \
                     (use 0 to train without one)"
                )));
            }
            let k = ((fraction * n as f64).round() as usize).clamp(1, n - 1);
            let mut order: Vec<usize> = (0..n).collect();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_5B11_7000_0001);
            order.shuffle(&mut rng);
            held = order[..k].to_vec();
            held.sort_unstable();
        }
        let mut is_held = vec![false; n];
        for &t in &held {
            is_held[t] = true;
        }
        let (mut train, mut validation) = (Vec::new(), Vec::new());
        for (t, windows) in self.trajectory_windows.iter().enumerate() {
            if is_held[t] {
                validation.extend(windows.clone());
            } else {
                train.extend(windows.clone());
            }
        }
        Ok(Split {
            train,
            validation,
            validation_trajectories: held,
            total_trajectories: n,
        })
    }

    /// Number of windows (one per real step).
    pub fn len(&self) -> usize {
        self.starts.len()
    }
    pub fn is_empty(&self) -> bool {
        self.starts.is_empty()
    }

    /// Writes window `w` into `tokens` ([T, token_dim]) and `terminal` ([T]).
    ///
    /// Token k starts at step b = start + k·L: `[R_b, s_b, a_b … a_{b+L-1}]`. A token whose first
    /// step lies past the trajectory end is padding (all 0, terminal 1). Inside a real token,
    /// actions past the end are 0, the dataset mean in normalized units.
    pub fn window_into(&self, w: usize, tokens: &mut [f32], terminal: &mut [f32]) {
        let s = self.shape;
        let width = 1 + s.obs_dim + s.act_dim;
        let d = s.token_dim();
        let start = self.starts[w];
        for k in 0..s.tokens_per_window {
            let token = &mut tokens[k * d..(k + 1) * d];
            let b = start + k * s.macro_len;
            if !self.valid[b] {
                token.fill(0.0);
                terminal[k] = 1.0;
                continue;
            }
            terminal[k] = 0.0;
            let row = &self.rows[b * width..(b + 1) * width];
            token[..1 + s.obs_dim].copy_from_slice(&row[..1 + s.obs_dim]);
            for j in 0..s.macro_len {
                let dst =
                    &mut token[1 + s.obs_dim + j * s.act_dim..1 + s.obs_dim + (j + 1) * s.act_dim];
                if self.valid[b + j] {
                    let r = (b + j) * width;
                    dst.copy_from_slice(&self.rows[r + 1 + s.obs_dim..r + width]);
                } else {
                    dst.fill(0.0);
                }
            }
        }
    }

    /// What follows each token of windows: the step c = b + L after token k's macro (b its first
    /// step). Returns, row-major, the normalized state s_c [B, T, O], the normalized return-to-go
    /// R_c [B, T] and `live` [B, T]: 1 where c is a step of the trajectory, else 0 (the
    /// trajectory ended inside the macro, or the token is padding) with state and return 0.
    /// With these a token's return R_b = r + γ^L·R_c can have its continuation R_c replaced by
    /// a value of s_c ([`crate::fitted_returns`]).
    pub fn successors(&self, windows: &[usize]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let s = self.shape;
        let (t, o) = (s.tokens_per_window, s.obs_dim);
        let width = 1 + o + s.act_dim;
        let mut states = vec![0f32; windows.len() * t * o];
        let mut returns = vec![0f32; windows.len() * t];
        let mut live = vec![0f32; windows.len() * t];
        for (i, &w) in windows.iter().enumerate() {
            for k in 0..t {
                let b = self.starts[w] + k * s.macro_len;
                let c = b + s.macro_len;
                if !(self.valid[b] && self.valid[c]) {
                    continue;
                }
                let row = &self.rows[c * width..(c + 1) * width];
                let j = i * t + k;
                returns[j] = row[0];
                states[j * o..(j + 1) * o].copy_from_slice(&row[1..1 + o]);
                live[j] = 1.0;
            }
        }
        (states, returns, live)
    }

    /// A batch of windows: tokens [B, T, token_dim] and terminal flags [B, T], row-major.
    pub fn batch(&self, windows: &[usize]) -> (Vec<f32>, Vec<f32>) {
        let t = self.shape.tokens_per_window;
        let d = self.shape.token_dim();
        let mut tokens = vec![0f32; windows.len() * t * d];
        let mut terminal = vec![0f32; windows.len() * t];
        for (i, &w) in windows.iter().enumerate() {
            self.window_into(
                w,
                &mut tokens[i * t * d..(i + 1) * t * d],
                &mut terminal[i * t..(i + 1) * t],
            );
        }
        (tokens, terminal)
    }
}
