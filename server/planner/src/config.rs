//! Planner options. Every field has the paper's default (ALGORITHM §4); the serialized form uses
//! the field names below (snake_case), and unknown fields are rejected.

use serde::{Deserialize, Serialize};

use super::error::PlannerError;
use super::model::ModelSpec;

/// The official code's hard-coded UCT constant.
pub const OFFICIAL_EXPLORATION: f32 = std::f32::consts::SQRT_2;
/// The official code's hard-coded tree discount.
pub const OFFICIAL_TREE_DISCOUNT: f32 = 0.99;

/// What the planner does per decision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PlannerMode {
    /// L-MAP: pre-construction + MCTS (the paper's planner).
    #[default]
    Mcts,
    /// "No search" ablation: decode the prior's most likely code argmax p(z|s0) and return its
    /// first action (one prior call, one one-token decode).
    PriorArgmax,
}

/// Which behaviour to reproduce where the paper and the official code differ (ALGORITHM §4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Compat {
    /// lmap's fixes: γ^L on every outcome return, widening on |C(s,z)| with the token-1 state,
    /// online expansion samples B codes and keeps them all, one visit per backup.
    #[default]
    Lmap,
    /// The official code as written (REF §4, §6): γ^{2L} on cached outcome returns, the widening
    /// test counts the chance node's siblings and adds the token-0 state, online expansion samples
    /// max(1, ⌊B·μ⌋) codes and keeps them all, visit counts grow by (kept codes)·(N+1) per
    /// backup and by N+1 at creation, N(s) is shared by equal states, a final one-token decode.
    /// c and γ must stay at √2 and 0.99.
    Official,
}

/// The tree policy at decision nodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Selection {
    /// `Q + c·sqrt(ln N(s) / N(s,z))` (the paper's choice).
    #[default]
    Uct,
    /// `Q + c·p(z|s)·sqrt(ln N(s) / N(s,z))` (the paper's ablation; the official
    /// `Node.p_best_child`).
    Puct,
}

/// How far outside the data a (state, code) pair lies, for the support penalty.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SupportMeasure {
    /// The decoder's reconstruction error of the state, mean_i (ŝ0_i − s_i)² in normalized
    /// units (the official code's out-of-distribution term, which it multiplies by zero).
    #[default]
    Reconstruction,
    /// −ln p(z|s): codes the behaviour data rarely took at that state.
    Prior,
    /// The spread of R̂0(s, z) over the model's decoder ensemble (`lmap-train ensemble`), in
    /// normalized return units: large where the data did not pin the return down, so the penalty
    /// is a lower confidence bound on the value. Needs a model with an ensemble.
    Ensemble,
}

/// How a path's value is backed up the tree (the returns are the decoder's normalized discounted
/// returns-to-go, which include every reward from their token on).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ValueBackup {
    /// The official code's: a code's first value is `(R̂0 + γ^L·Σ_j R̂1_j) / (N + 1)` and a leaf's
    /// return-to-go is backed up alone, discounted by γ^{L·j}. What a path earns before its leaf
    /// counts nowhere, so of two paths the one that earns later looks better.
    #[default]
    LeafReturns,
    /// A code's first value is its return-to-go R̂0(s, z); a backup through it adds what the path
    /// below does better than the data's continuation: `Q(s, z) ← R̂0 − β·support
    /// + γ^L·(1 − p_term)·(G − R̂1)`, with G the value backed up from below and R̂1, p_term the
    /// decoder's for the outcome the path took. So each macro on the path counts its predicted
    /// rewards, `R̂0 − γ^L·R̂1`, and nothing is counted past a predicted terminal.
    PathRewards,
}

/// All planner options. Defaults are the paper's locomotion settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerConfig {
    /// Search or the no-search ablation.
    pub mode: PlannerMode,
    /// lmap's fixes or the official code's behaviour.
    pub compat: Compat,
    /// UCT or pUCT.
    pub selection: Selection,
    /// M: distinct codes sampled at the root (without replacement).
    pub root_candidates: u32,
    /// λ: fraction of the root candidates kept (top ⌊λ·M⌋ by q, at least 1).
    pub root_keep_ratio: f32,
    /// N: outcome codes sampled per code (with replacement).
    pub outcome_samples: u32,
    /// B: codes sampled per deeper state (pre-construction and online expansion).
    pub codes_per_state: u32,
    /// μ: fraction of the B codes kept at deeper pre-construction levels.
    pub keep_ratio: f32,
    /// D: depth in macros; pre-construction builds D levels, selection stops at depth D−1.
    pub depth: u32,
    /// Levels pre-constructed before the iterations; 0 means all D (the official behaviour).
    /// Fewer leave the deeper levels to the search's batched online expansion, so that a time
    /// budget buys the nodes the search actually visits first (budget-aware expansion).
    pub prebuild_depth: u32,
    /// Progressive widening on/off (off: chance nodes only pick among known outcomes).
    pub widening: bool,
    /// α: widening exponent, in [0, 1].
    pub widening_alpha: f32,
    /// ε: widening scale, > 0.
    pub widening_epsilon: f32,
    /// Parallel expansion on/off. Off: an uncached leaf is expanded with one code (its N
    /// outcomes) instead of B.
    pub parallel_expansion: bool,
    /// c: exploration constant of UCT / pUCT.
    pub exploration: f32,
    /// γ: tree discount; outcome returns are discounted by γ^L, the j-th ancestor's backup by
    /// γ^{L·j}.
    pub tree_discount: f32,
    /// Iteration cap per decision (the first iteration expands the root).
    pub iterations: u32,
    /// Leaves selected per round (with virtual loss) and expanded in one batch, counted in leaves
    /// of the paper's size (see [`PlannerConfig::round_leaves`]). 1 = sequential MCTS.
    pub leaf_batch: u32,
    /// Virtual visits added per pending selection (in visit units), each valued at the lowest q
    /// seen in the tree.
    pub virtual_loss: f32,
    /// Maximum nodes (decision + chance) of one tree; the search stops before exceeding it.
    pub max_nodes: u32,
    /// Keep the tree between decisions of an episode and re-root when the observation matches a
    /// predicted next state.
    pub warm_trees: bool,
    /// Re-rooting tolerance: RMS distance sqrt(mean_i (s_i − ŝ_i)²) in normalized state units.
    pub reroot_tolerance: f32,
    /// β of the support penalty: a code's value at a state is lowered by β times how far
    /// outside the data the pair lies, by `support_measure`, so that the search stops trusting the
    /// returns the decoder predicts where it has not been trained. 0 turns it off.
    pub support_penalty: f32,
    /// What measures the distance from the data for `support_penalty`.
    pub support_measure: SupportMeasure,
    /// How a path's value is backed up (`compat = official` needs `leaf_returns`).
    pub value_backup: ValueBackup,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        PlannerConfig {
            mode: PlannerMode::Mcts,
            compat: Compat::Lmap,
            selection: Selection::Uct,
            root_candidates: 16,
            root_keep_ratio: 0.5,
            outcome_samples: 4,
            codes_per_state: 4,
            keep_ratio: 0.5,
            depth: 3,
            prebuild_depth: 0,
            widening: true,
            widening_alpha: 0.1,
            widening_epsilon: 1.0,
            parallel_expansion: true,
            exploration: OFFICIAL_EXPLORATION,
            tree_discount: OFFICIAL_TREE_DISCOUNT,
            iterations: 100,
            leaf_batch: 1,
            virtual_loss: 1.0,
            max_nodes: 200_000,
            warm_trees: true,
            reroot_tolerance: 0.05,
            support_penalty: 0.0,
            support_measure: SupportMeasure::Reconstruction,
            value_backup: ValueBackup::LeafReturns,
        }
    }
}

fn bad(field: &'static str, reason: impl Into<String>) -> PlannerError {
    PlannerError::Config {
        field,
        reason: reason.into(),
    }
}

/// ⌊n·ratio⌋ clamped to [1, n] (the official `max(1, int(n·ratio))`).
pub(crate) fn keep_count(n: u32, ratio: f32) -> u32 {
    (((n as f64) * (ratio as f64)).floor() as u32).clamp(1, n.max(1))
}

/// A planner setting that [`PlannerConfig::overlay`] could not apply.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{key}: {reason}")]
pub struct OverlayError {
    /// The key, as spelled in the serialized config.
    pub key: String,
    /// Why it was refused.
    pub reason: String,
}

/// `KEY=VALUE` settings as a partial config for [`PlannerConfig::overlay`]: a VALUE that parses
/// as JSON is that value (`3`, `true`), any other is a string (`prior`). A later KEY wins.
pub fn parse_sets(
    sets: &[String],
) -> Result<serde_json::Map<String, serde_json::Value>, OverlayError> {
    let mut map = serde_json::Map::new();
    for s in sets {
        let (k, raw) = s.split_once('=').ok_or_else(|| OverlayError {
            key: s.clone(),
            reason: "is not KEY=VALUE".into(),
        })?;
        let raw = raw.trim();
        let val = serde_json::from_str(raw).unwrap_or(serde_json::Value::String(raw.into()));
        map.insert(k.trim().to_string(), val);
    }
    Ok(map)
}

impl PlannerConfig {
    /// Whether the values read the decoder ensemble's spread (an expansion's decode asks for it).
    pub fn uses_spread(&self) -> bool {
        self.support_penalty > 0.0 && self.support_measure == SupportMeasure::Ensemble
    }

    /// γ^L: the discount of one macro action of `macro_len` steps (outcome returns and every
    /// backup level use it).
    pub fn macro_discount(&self, macro_len: usize) -> f64 {
        (self.tree_discount as f64).powi(macro_len as i32)
    }

    /// This config with the values of `set` (serialized field names, their serde values) in
    /// place of its own: the one way a partial planner config is applied (the server's
    /// `--planner KEY=VALUE`, a model manifest's `planner` defaults). Keys are applied in order
    /// and the error names the first one that is unknown or does not parse; ranges are
    /// [`PlannerConfig::validate`]'s.
    pub fn overlay(
        &self,
        set: &serde_json::Map<String, serde_json::Value>,
    ) -> Result<PlannerConfig, OverlayError> {
        let refuse = |key: &str, reason: String| OverlayError {
            key: key.to_string(),
            reason,
        };
        let mut out = self.clone();
        for (key, value) in set {
            let mut v = serde_json::to_value(&out).map_err(|e| refuse(key, e.to_string()))?;
            let obj = v
                .as_object_mut()
                .ok_or_else(|| refuse(key, "the config is not an object".into()))?;
            if !obj.contains_key(key) {
                return Err(refuse(key, "unknown planner option".into()));
            }
            obj.insert(key.clone(), value.clone());
            out = serde_json::from_value(v).map_err(|e| refuse(key, e.to_string()))?;
        }
        Ok(out)
    }

    /// Checks every field's range, and the sizes against the model. The error names the field.
    pub fn validate(&self, spec: &ModelSpec) -> Result<(), PlannerError> {
        spec.validate()?;
        let k = spec.codebook_size as u64;
        let pos_int = |field, v: u32| {
            if v == 0 {
                Err(bad(field, "must be at least 1"))
            } else {
                Ok(())
            }
        };
        pos_int("root_candidates", self.root_candidates)?;
        pos_int("outcome_samples", self.outcome_samples)?;
        pos_int("codes_per_state", self.codes_per_state)?;
        pos_int("depth", self.depth)?;
        pos_int("iterations", self.iterations)?;
        pos_int("leaf_batch", self.leaf_batch)?;
        if self.root_candidates as u64 > k {
            return Err(bad(
                "root_candidates",
                format!("{} exceeds the codebook size {k}", self.root_candidates),
            ));
        }
        if self.codes_per_state as u64 > k {
            return Err(bad(
                "codes_per_state",
                format!("{} exceeds the codebook size {k}", self.codes_per_state),
            ));
        }
        if self.outcome_samples > 1024 {
            return Err(bad("outcome_samples", "must be at most 1024"));
        }
        if self.depth > 16 {
            return Err(bad("depth", "must be at most 16"));
        }
        if self.leaf_batch > 4096 {
            return Err(bad("leaf_batch", "must be at most 4096"));
        }
        let ratio = |field, v: f32| {
            if v.is_finite() && v > 0.0 && v <= 1.0 {
                Ok(())
            } else {
                Err(bad(field, format!("{v} is not in (0, 1]")))
            }
        };
        ratio("root_keep_ratio", self.root_keep_ratio)?;
        ratio("keep_ratio", self.keep_ratio)?;
        ratio("tree_discount", self.tree_discount)?;
        if !(self.widening_alpha.is_finite() && (0.0..=1.0).contains(&self.widening_alpha)) {
            return Err(bad("widening_alpha", "must be in [0, 1]"));
        }
        if !(self.widening_epsilon.is_finite() && self.widening_epsilon > 0.0) {
            return Err(bad("widening_epsilon", "must be finite and > 0"));
        }
        if !(self.exploration.is_finite() && self.exploration >= 0.0) {
            return Err(bad("exploration", "must be finite and >= 0"));
        }
        if !(self.virtual_loss.is_finite() && self.virtual_loss >= 0.0) {
            return Err(bad("virtual_loss", "must be finite and >= 0"));
        }
        if !(self.reroot_tolerance.is_finite() && self.reroot_tolerance >= 0.0) {
            return Err(bad("reroot_tolerance", "must be finite and >= 0"));
        }
        if !(self.support_penalty.is_finite() && self.support_penalty >= 0.0) {
            return Err(bad("support_penalty", "must be finite and >= 0"));
        }
        let min_nodes = 1 + self.root_candidates.max(self.codes_per_state) + self.depth + 1;
        if self.max_nodes < min_nodes {
            return Err(bad(
                "max_nodes",
                format!(
                    "{} cannot hold one root expansion and one path (need {min_nodes})",
                    self.max_nodes
                ),
            ));
        }
        if self.compat == Compat::Official {
            if self.exploration != OFFICIAL_EXPLORATION {
                return Err(bad(
                    "exploration",
                    "compat = official fixes the exploration constant at sqrt(2)",
                ));
            }
            if self.tree_discount != OFFICIAL_TREE_DISCOUNT {
                return Err(bad(
                    "tree_discount",
                    "compat = official fixes the tree discount at 0.99",
                ));
            }
            if self.value_backup != ValueBackup::LeafReturns {
                return Err(bad(
                    "value_backup",
                    "compat = official backs up the leaf returns (leaf_returns)",
                ));
            }
        }
        Ok(())
    }

    /// Sets the fields `compat = official` fixes (exploration, tree discount, value backup; see
    /// [`Self::validate`]) to the official planner's values, except those `named` says a request
    /// set itself: asking for the official planner must not inherit a model's lmap defaults.
    pub fn take_official_fixed(&mut self, named: impl Fn(&str) -> bool) {
        if !named("exploration") {
            self.exploration = OFFICIAL_EXPLORATION;
        }
        if !named("tree_discount") {
            self.tree_discount = OFFICIAL_TREE_DISCOUNT;
        }
        if !named("value_backup") {
            self.value_backup = ValueBackup::LeafReturns;
        }
    }

    /// Levels pre-construction builds: `prebuild_depth`, or all D when it is 0 or larger, and
    /// always all D under `compat = official` (the official planner has no online expansion).
    pub fn prebuild_levels(&self) -> u32 {
        if self.prebuild_depth == 0 || self.compat == Compat::Official {
            self.depth
        } else {
            self.prebuild_depth.min(self.depth)
        }
    }

    /// Codes kept at the root after pre-construction: max(1, ⌊λ·M⌋).
    pub fn root_keep(&self) -> u32 {
        keep_count(self.root_candidates, self.root_keep_ratio)
    }

    /// Codes kept at deeper pre-construction levels: max(1, ⌊μ·B⌋).
    pub fn deep_keep(&self) -> u32 {
        keep_count(self.codes_per_state, self.keep_ratio)
    }

    /// Codes sampled (and all kept) by an online expansion of an uncached leaf.
    pub fn online_codes(&self) -> u32 {
        if !self.parallel_expansion {
            1
        } else if self.compat == Compat::Official {
            self.deep_keep()
        } else {
            self.codes_per_state
        }
    }

    /// Leaves a round selects: `leaf_batch` leaves of the paper's size (B·N = 16·4 decode rows
    /// each), fewer when each leaf needs more rows, so that a round of heavy settings costs the
    /// model about what a default round does and one decision cannot hold a pass for long.
    pub fn round_leaves(&self) -> u32 {
        const PAPER_LEAF_ROWS: u64 = 16 * 4;
        let per_leaf = (self.online_codes() as u64 * self.outcome_samples as u64).max(1);
        let leaves = self.leaf_batch as u64 * PAPER_LEAF_ROWS / per_leaf;
        leaves.clamp(1, self.leaf_batch as u64) as u32
    }

    /// Most chance children one expansion can create.
    pub(crate) fn max_children(&self) -> u32 {
        self.root_keep()
            .max(self.deep_keep())
            .max(self.online_codes())
            .max(self.codes_per_state)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sets(kv: &[&str]) -> serde_json::Map<String, serde_json::Value> {
        parse_sets(&kv.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap()
    }

    #[test]
    fn an_overlay_replaces_only_the_keys_it_names() {
        let base = PlannerConfig {
            depth: 5,
            ..PlannerConfig::default()
        };
        let c = base
            .overlay(&sets(&[
                "support_penalty=3",
                "support_measure=prior",
                "widening=false",
            ]))
            .unwrap();
        assert_eq!(
            (c.support_penalty, c.support_measure, c.widening, c.depth),
            (3.0, SupportMeasure::Prior, false, 5)
        );
        assert_eq!(base.overlay(&serde_json::Map::new()).unwrap(), base);
    }

    #[test]
    fn an_overlay_error_names_the_key() {
        let base = PlannerConfig::default();
        let e = base.overlay(&sets(&["depth=2", "bogus=1"])).unwrap_err();
        assert_eq!(
            (e.key.as_str(), e.reason.as_str()),
            ("bogus", "unknown planner option")
        );
        let e = base
            .overlay(&sets(&["support_measure=nearest"]))
            .unwrap_err();
        assert_eq!(e.key, "support_measure");
        assert!(e.reason.contains("nearest"), "{}", e.reason);
        let e = base.overlay(&sets(&["depth=deep"])).unwrap_err();
        assert_eq!(e.key, "depth");
        let e = parse_sets(&["depth".to_string()]).unwrap_err();
        assert_eq!(e.to_string(), "depth: is not KEY=VALUE");
    }
}
