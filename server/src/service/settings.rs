//! The planner settings on the wire: one table row per `PlannerSettings` field, naming the
//! [`PlannerConfig`] field it carries, how the config's value is reported and how an override
//! is checked and applied. [`settings_of`], [`apply_overrides`] and the mapping of planner
//! config errors to request fields ([`wire_name`]) all read this one table.

use lmap_planner::{
    Compat, ModelSpec, PlannerConfig, PlannerMode, Selection, SupportMeasure, ValueBackup,
};

use crate::config::{LimitsConfig, ServerConfig};
use crate::error::ServeError;
use crate::proto::PlannerSettings;

/// One planner setting on the wire.
pub struct Setting {
    /// The `PlannerSettings` field; errors name it `overrides.<wire>`.
    pub wire: &'static str,
    /// The [`PlannerConfig`] field it carries, as `PlannerError::Config` names it.
    pub config: &'static str,
    /// Reports the config's value in the wire message.
    show: fn(&PlannerConfig, &mut PlannerSettings),
    /// Applies the override when the message sets it; Err(why) when it is out of range.
    apply: fn(&PlannerSettings, &mut PlannerConfig, &LimitsConfig) -> Result<(), String>,
}

fn in_range(v: u32, max: u32) -> Result<u32, String> {
    if v == 0 || v > max {
        Err(format!("{v} is not in [1, {max}]"))
    } else {
        Ok(v)
    }
}

fn finite(v: f32) -> Result<f32, String> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err("must be finite".into())
    }
}

/// `"a"`, `"a" or "b"`, `"a", "b" or "c"`.
fn one_of(names: &[&str]) -> String {
    let quoted: Vec<String> = names.iter().map(|n| format!("{n:?}")).collect();
    match quoted.split_last() {
        Some((last, [])) => last.clone(),
        Some((last, rest)) => format!("{} or {last}", rest.join(", ")),
        None => String::new(),
    }
}

/// A count in [1, limit].
macro_rules! count {
    ($wire:ident => $cfg:ident, at most $max:ident) => {
        Setting {
            wire: stringify!($wire),
            config: stringify!($cfg),
            show: |c, s| s.$wire = Some(c.$cfg),
            apply: |o, c, l| {
                if let Some(v) = o.$wire {
                    c.$cfg = in_range(v, l.$max)?;
                }
                Ok(())
            },
        }
    };
}

/// A finite real (its range is the planner's check).
macro_rules! real {
    ($wire:ident => $cfg:ident) => {
        Setting {
            wire: stringify!($wire),
            config: stringify!($cfg),
            show: |c, s| s.$wire = Some(c.$cfg),
            apply: |o, c, _| {
                if let Some(v) = o.$wire {
                    c.$cfg = finite(v)?;
                }
                Ok(())
            },
        }
    };
}

/// A switch.
macro_rules! flag {
    ($wire:ident => $cfg:ident) => {
        Setting {
            wire: stringify!($wire),
            config: stringify!($cfg),
            show: |c, s| s.$wire = Some(c.$cfg),
            apply: |o, c, _| {
                if let Some(v) = o.$wire {
                    c.$cfg = v;
                }
                Ok(())
            },
        }
    };
}

/// One of an enum's variants, by name.
macro_rules! choice {
    ($wire:ident => $cfg:ident: $ty:ident { $($var:ident = $name:literal),+ $(,)? }) => {
        Setting {
            wire: stringify!($wire),
            config: stringify!($cfg),
            show: |c, s| s.$wire = Some(match c.$cfg { $($ty::$var => $name),+ }.into()),
            apply: |o, c, _| {
                if let Some(v) = &o.$wire {
                    c.$cfg = match v.as_str() {
                        $($name => $ty::$var,)+
                        _ => return Err(format!("{v:?} is not {}", one_of(&[$($name),+]))),
                    };
                }
                Ok(())
            },
        }
    };
}

/// Every `PlannerSettings` field, in proto order (overrides are checked in this order).
pub static SETTINGS: [Setting; 21] = [
    count!(root_candidates => root_candidates, at most max_root_candidates),
    real!(root_keep_ratio => root_keep_ratio),
    count!(outcome_samples => outcome_samples, at most max_outcome_samples),
    count!(codes_per_state => codes_per_state, at most max_root_candidates),
    real!(keep_ratio => keep_ratio),
    count!(depth => depth, at most max_depth),
    count!(iterations => iterations, at most max_iterations),
    real!(exploration => exploration),
    real!(widening_alpha => widening_alpha),
    real!(widening_epsilon => widening_epsilon),
    count!(leaf_parallelism => leaf_batch, at most max_leaf_parallelism),
    choice!(selection => selection: Selection { Uct = "uct", Puct = "puct" }),
    choice!(compat => compat: Compat { Lmap = "lmap", Official = "official" }),
    flag!(widening => widening),
    flag!(parallel_expansion => parallel_expansion),
    Setting {
        wire: "no_search",
        config: "mode",
        show: |c, s| s.no_search = Some(c.mode == PlannerMode::PriorArgmax),
        apply: |o, c, _| {
            if let Some(v) = o.no_search {
                c.mode = if v {
                    PlannerMode::PriorArgmax
                } else {
                    PlannerMode::Mcts
                };
            }
            Ok(())
        },
    },
    real!(tree_discount => tree_discount),
    real!(reroot_tolerance => reroot_tolerance),
    real!(support_penalty => support_penalty),
    choice!(support_measure => support_measure: SupportMeasure {
        Prior = "prior",
        Reconstruction = "reconstruction",
        Ensemble = "ensemble",
    }),
    choice!(value_backup => value_backup: ValueBackup {
        PathRewards = "path_rewards",
        LeafReturns = "leaf_returns",
    }),
];

/// The `PlannerSettings` field that carries the [`PlannerConfig`] field `config`, if any.
pub fn wire_name(config: &str) -> Option<&'static str> {
    SETTINGS.iter().find(|s| s.config == config).map(|s| s.wire)
}

/// The wire form of planner settings (every field set).
pub fn settings_of(c: &PlannerConfig) -> PlannerSettings {
    let mut s = PlannerSettings::default();
    for setting in &SETTINGS {
        (setting.show)(c, &mut s);
    }
    s
}

/// Applies `overrides` to `base`, checking each against the server limits and then the whole
/// config against the model; errors name `overrides.<field>`. A request for `compat = official`
/// that does not name `value_backup` gets the official backup (leaf returns) whatever the model's
/// default: asking for the official planner is asking for its values too.
pub fn apply_overrides(
    base: &PlannerConfig,
    overrides: &PlannerSettings,
    cfg: &ServerConfig,
    spec: &ModelSpec,
) -> Result<PlannerConfig, ServeError> {
    let mut c = base.clone();
    for setting in &SETTINGS {
        (setting.apply)(overrides, &mut c, &cfg.limits)
            .map_err(|why| ServeError::invalid(format!("overrides.{}", setting.wire), why))?;
    }
    if c.compat == Compat::Official && overrides.compat.is_some() {
        c.take_official_fixed(|field| match field {
            "exploration" => overrides.exploration.is_some(),
            "tree_discount" => overrides.tree_discount.is_some(),
            "value_backup" => overrides.value_backup.is_some(),
            _ => false,
        });
    }
    c.max_nodes = c.max_nodes.min(cfg.limits.max_tree_nodes);
    c.validate(spec)?;
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> ModelSpec {
        ModelSpec {
            obs_dim: 3,
            act_dim: 2,
            macro_len: 3,
            codebook_size: 64,
        }
    }

    #[test]
    fn every_wire_field_is_reported() {
        // Destructured without `..`: a new proto field fails to compile until it has a row.
        let PlannerSettings {
            root_candidates,
            root_keep_ratio,
            outcome_samples,
            codes_per_state,
            keep_ratio,
            depth,
            iterations,
            exploration,
            widening_alpha,
            widening_epsilon,
            leaf_parallelism,
            selection,
            compat,
            widening,
            parallel_expansion,
            no_search,
            tree_discount,
            reroot_tolerance,
            support_penalty,
            support_measure,
            value_backup,
        } = settings_of(&PlannerConfig::default());
        let set = [
            root_candidates.is_some(),
            root_keep_ratio.is_some(),
            outcome_samples.is_some(),
            codes_per_state.is_some(),
            keep_ratio.is_some(),
            depth.is_some(),
            iterations.is_some(),
            exploration.is_some(),
            widening_alpha.is_some(),
            widening_epsilon.is_some(),
            leaf_parallelism.is_some(),
            selection.is_some(),
            compat.is_some(),
            widening.is_some(),
            parallel_expansion.is_some(),
            no_search.is_some(),
            tree_discount.is_some(),
            reroot_tolerance.is_some(),
            support_penalty.is_some(),
            support_measure.is_some(),
            value_backup.is_some(),
        ];
        assert!(set.iter().all(|&s| s), "{set:?}");
        let mut names: Vec<&str> = SETTINGS.iter().map(|s| s.wire).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), SETTINGS.len());
    }

    #[test]
    fn reported_settings_applied_as_overrides_give_the_same_config() {
        let cfg = ServerConfig::default();
        let c = PlannerConfig {
            max_nodes: cfg.limits.max_tree_nodes.min(200_000),
            selection: Selection::Puct,
            mode: PlannerMode::PriorArgmax,
            root_candidates: 24,
            depth: 2,
            leaf_batch: 8,
            widening: false,
            keep_ratio: 0.25,
            reroot_tolerance: 0.5,
            support_penalty: 2.5,
            support_measure: SupportMeasure::Prior,
            value_backup: ValueBackup::PathRewards,
            ..PlannerConfig::default()
        };
        let back = apply_overrides(&PlannerConfig::default(), &settings_of(&c), &cfg, &spec());
        assert_eq!(back, Ok(c));
    }

    #[test]
    fn asking_for_the_official_planner_gets_what_it_fixes_unless_the_request_names_it() {
        let cfg = ServerConfig::default();
        let model_default = PlannerConfig {
            value_backup: ValueBackup::PathRewards,
            exploration: 1.0,
            tree_discount: 0.95,
            ..PlannerConfig::default()
        };
        let official = PlannerSettings {
            compat: Some("official".into()),
            ..Default::default()
        };
        let c = apply_overrides(&model_default, &official, &cfg, &spec()).unwrap();
        assert_eq!(
            (c.compat, c.value_backup, c.exploration, c.tree_discount),
            (
                Compat::Official,
                ValueBackup::LeafReturns,
                lmap_planner::OFFICIAL_EXPLORATION,
                lmap_planner::OFFICIAL_TREE_DISCOUNT
            )
        );
        let contradictions = [
            PlannerSettings {
                value_backup: Some("path_rewards".into()),
                ..official.clone()
            },
            PlannerSettings {
                exploration: Some(1.0),
                ..official.clone()
            },
            PlannerSettings {
                tree_discount: Some(0.95),
                ..official.clone()
            },
        ];
        for (request, field) in
            contradictions
                .iter()
                .zip(["value_backup", "exploration", "tree_discount"])
        {
            let e = apply_overrides(&model_default, request, &cfg, &spec()).unwrap_err();
            assert!(e.to_string().contains(field), "{field}: {e}");
        }
    }

    #[test]
    fn planner_config_fields_map_to_their_wire_names() {
        assert_eq!(wire_name("leaf_batch"), Some("leaf_parallelism"));
        assert_eq!(wire_name("mode"), Some("no_search"));
        assert_eq!(wire_name("depth"), Some("depth"));
        assert_eq!(wire_name("max_nodes"), None);
        let cfg = ServerConfig::default();
        // Finite, so past the table's check; the planner's own range check names the wire field.
        let e = apply_overrides(
            &PlannerConfig::default(),
            &PlannerSettings {
                leaf_parallelism: Some(4),
                exploration: Some(-1.0),
                ..Default::default()
            },
            &cfg,
            &spec(),
        )
        .unwrap_err();
        assert_eq!(e.field(), "overrides.exploration");
        let e = apply_overrides(
            &PlannerConfig::default(),
            &PlannerSettings {
                selection: Some("best".into()),
                ..Default::default()
            },
            &cfg,
            &spec(),
        )
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "overrides.selection: \"best\" is not \"uct\" or \"puct\""
        );
    }
}
