//! Several models in one server: StartEpisode names one (or none while only one is served),
//! GetModelInfo describes one or lists them all, every Act is checked and planned with its
//! episode's model, and the executor's metrics carry the model's name.

mod common;

use std::sync::Arc;

use common::*;
use lmap_planner::fake::{RandomWorld, WorldEvaluator};
use lmap_planner::{Evaluator, ModelSpec};
use lmap_server::proto;
use lmap_server::repository::ServedModel;
use lmap_server::server::{self, Backend};
use lmap_server::service::ModelIdentity;
use tonic::Code;

/// A fake model of other sizes than [`SPEC`].
const WIDE: ModelSpec = ModelSpec {
    obs_dim: 6,
    act_dim: 3,
    macro_len: 2,
    codebook_size: 16,
};

/// `defaults`: the planner settings its manifest asks for (an object of `PlannerConfig` names).
fn world_backend(name: &str, spec: ModelSpec, defaults: serde_json::Value) -> Backend {
    Backend {
        spec,
        identity: ModelIdentity {
            env_id: format!("fake/{name}"),
            name: name.into(),
            digest: format!("sha256:{name}"),
            precision: "f32".into(),
            precision_reason: "fake: configured".into(),
            decoder_heads: 1,
        },
        normalizer: None,
        factory: Arc::new(move |_| {
            Ok(Box::new(WorldEvaluator::new(RandomWorld::new(spec, 5))) as Box<dyn Evaluator>)
        }),
        planner_defaults: defaults.as_object().unwrap().clone(),
    }
}

fn start_on(model: &str, id: &str) -> proto::StartEpisodeRequest {
    proto::StartEpisodeRequest {
        model: model.into(),
        ..start_req(id, 3)
    }
}

#[tokio::test]
async fn two_models_in_one_server_each_episode_plans_with_the_one_it_named() {
    let _ = lmap_server::metrics::install();
    let cfg = test_config();
    let models = vec![
        ServedModel::start(
            "narrow",
            "1",
            world_backend("narrow", SPEC, serde_json::json!({})),
            &cfg.executor,
        ),
        ServedModel::start(
            "wide",
            "7",
            world_backend(
                "wide",
                WIDE,
                serde_json::json!({"compat": "official", "support_penalty": 2.0, "support_measure": "prior"}),
            ),
            &cfg.executor,
        ),
    ];
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let running = server::spawn_models(cfg, models, listener).await.unwrap();
    running.ready().await;
    let mut c = connect(running.addr).await;

    // No name: the server's fields and every model.
    let all = c
        .get_model_info(proto::GetModelInfoRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(all.obs_dim, 0, "no single model to describe");
    let listed: Vec<_> = all
        .models
        .iter()
        .map(|m| (m.model_name.as_str(), m.model_version.as_str(), m.obs_dim))
        .collect();
    assert_eq!(listed, vec![("narrow", "1", 4), ("wide", "7", 6)]);
    let wide = c
        .get_model_info(proto::GetModelInfoRequest {
            model: "wide".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!((wide.env_id.as_str(), wide.act_dim), ("fake/wide", 3));
    assert_eq!(wide.limits.unwrap().max_root_candidates, 16);
    // An imported official checkpoint's episodes search the official way unless they override it.
    let compat = |i: &proto::ModelInfo| i.planner_defaults.clone().unwrap().compat.unwrap();
    assert_eq!(compat(&wide), "official");
    assert_eq!(compat(&all.models[0]), "lmap");
    // A manifest's support penalty is its model's default too, and the other model's stays off.
    let support = |i: &proto::ModelInfo| {
        let d = i.planner_defaults.clone().unwrap();
        (d.support_penalty.unwrap(), d.support_measure.unwrap())
    };
    assert_eq!(support(&wide), (2.0, "prior".to_string()));
    assert_eq!(support(&all.models[0]), (0.0, "reconstruction".to_string()));

    // Naming is required with two models; unknown and malformed names name the field.
    let e = c.start_episode(start_req("x", 1)).await.unwrap_err();
    assert_status(&e, Code::InvalidArgument, "model", None);
    assert!(e.message().contains("narrow, wide"), "{}", e.message());
    let e = c.start_episode(start_on("nope", "x")).await.unwrap_err();
    assert_status(&e, Code::NotFound, "model", None);
    let e = c.start_episode(start_on("a/b", "x")).await.unwrap_err();
    assert_status(&e, Code::InvalidArgument, "model", None);
    let e = c
        .get_model_info(proto::GetModelInfoRequest {
            model: "nope".into(),
        })
        .await
        .unwrap_err();
    assert_status(&e, Code::NotFound, "model", None);

    let n = c
        .start_episode(start_on("narrow", "n"))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (n.model.as_str(), n.model_version.as_str()),
        ("narrow", "1")
    );
    let w = c
        .start_episode(start_on("wide", "w"))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((w.model.as_str(), w.model_version.as_str()), ("wide", "7"));
    let ws = w.settings.unwrap();
    assert_eq!(ws.compat.as_deref(), Some("official"));
    assert_eq!(ws.support_penalty, Some(2.0));
    assert_eq!(n.settings.clone().unwrap().compat.as_deref(), Some("lmap"));
    let overridden = proto::StartEpisodeRequest {
        overrides: Some(proto::PlannerSettings {
            compat: Some("lmap".into()),
            support_penalty: Some(0.0),
            ..Default::default()
        }),
        ..start_on("wide", "w2")
    };
    let w2 = c.start_episode(overridden).await.unwrap().into_inner();
    let w2 = w2.settings.unwrap();
    assert_eq!(w2.compat.as_deref(), Some("lmap"));
    assert_eq!(w2.support_penalty, Some(0.0));
    // Each Act is checked against its own episode's model.
    let a = c.act(act_req("n", obs(0.1))).await.unwrap().into_inner();
    assert_eq!(a.action.len(), 2);
    let e = c.act(act_req("w", obs(0.1))).await.unwrap_err();
    assert_status(&e, Code::InvalidArgument, "observation", None);
    assert!(e.message().contains("obs_dim 6"), "{}", e.message());
    let a = c
        .act(act_req("w", vec![0.1; 6]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((a.action.len(), a.macro_actions.len()), (3, 6));

    let text = render();
    for model in ["narrow", "wide"] {
        let d = metric_sum(&text, "lmap_decisions_total", &[("model", model)]);
        assert!(d >= 1.0, "no decisions of {model} in\n{text}");
        let info = metric_sum(&text, "lmap_model_info", &[("model", model)]);
        assert_eq!(info, 1.0, "{model}: lmap_model_info");
    }
    running.stop().await.unwrap();
}
