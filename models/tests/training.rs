//! `lmap-train` as a researcher runs it: crash-safe checkpoints (kill -9 anywhere, run the same
//! command again), metrics.jsonl and its plot, and the validation split that selects the served
//! weights. These tests start the real binary.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use lmap_models::checkpoint::{
    load_tensors, new_vqvae, read_manifest, verify_file, FileRecord, Manifest, MANIFEST_FILE,
    PRIOR_FILE, VQVAE_FILE,
};
use lmap_models::dataset::{RawDataset, TokenDataset};
use lmap_models::train::{batch_windows, eval_vqvae, read_metrics, MetricsLine};
use lmap_models::Checkpoint;
use tch::Device;

const BIN: &str = env!("CARGO_BIN_EXE_lmap-train");
const ENV: &str = "synthetic/PointMass-v0";

fn cmd(args: &[&str]) -> Command {
    let mut c = Command::new(BIN);
    c.args(args).env("LMAP_THREADS", "1");
    c
}

fn run(args: &[&str]) -> Output {
    cmd(args).output().expect("lmap-train starts")
}

fn text(o: &Output) -> String {
    format!(
        "status {:?}\nstdout:\n{}\nstderr:\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn ok(args: &[&str]) -> Output {
    let o = run(args);
    assert!(
        o.status.success(),
        "lmap-train {args:?} failed:\n{}",
        text(&o)
    );
    o
}

fn err(args: &[&str]) -> String {
    let o = run(args);
    assert!(
        !o.status.success(),
        "lmap-train {args:?} succeeded:\n{}",
        text(&o)
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The synthetic point-mass data: 2,400 steps in 40 trajectories of 60.
fn dataset(dir: &Path) -> PathBuf {
    let path = dir.join("data.hdf5");
    let p = path.to_str().unwrap();
    ok(&[
        "synth",
        "--out",
        p,
        "--steps",
        "2400",
        "--episode-len",
        "60",
        "--seed",
        "1",
    ]);
    path
}

/// An `lmap-train COMMAND` invocation on `data` with the tests' small settings (batch 32, lr
/// 1e-3, seed 3, quiet) and the command's own flags.
fn train_args(command: &str, data: &Path, flags: &[(&str, String)]) -> Vec<String> {
    let mut a: Vec<String> = [
        command,
        "--batch-size",
        "32",
        "--lr",
        "1e-3",
        "--seed",
        "3",
        "--quiet",
    ]
    .map(String::from)
    .to_vec();
    a.extend(["--data".into(), data.display().to_string()]);
    for (flag, value) in flags {
        a.extend([format!("--{flag}"), value.clone()]);
    }
    a
}

fn path(p: &Path) -> String {
    p.display().to_string()
}

/// A model small enough that a step costs a few milliseconds, checkpointed every `every` steps.
fn vqvae_args(data: &Path, out: &Path, steps: u64, every: u64) -> Vec<String> {
    let flags = [
        ("env", ENV.into()),
        ("width", "32".into()),
        ("heads", "2".into()),
        ("layers", "1".into()),
        ("codebook-size", "16".into()),
        ("code-dim", "8".into()),
        ("eval-every", "10".into()),
        ("val-fraction", "0.1".into()),
        ("out", path(out)),
        ("steps", steps.to_string()),
        ("checkpoint-every", every.to_string()),
    ];
    train_args("vqvae", data, &flags)
}

fn prior_args(data: &Path, ckpt: &Path, steps: u64, every: u64) -> Vec<String> {
    let flags = [
        ("ckpt", path(ckpt)),
        ("eval-every", "10".into()),
        ("steps", steps.to_string()),
        ("checkpoint-every", every.to_string()),
    ];
    train_args("prior", data, &flags)
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

/// What must not depend on interruptions: the served weights' digests and every logged loss
/// (tokens/s is a timing and is left out); of one phase, or (`None`) both.
fn outcome(dir: &Path, phase: Option<&str>) -> (BTreeMap<String, FileRecord>, Vec<MetricsLine>) {
    let m = read_manifest(dir).unwrap();
    let lines = read_metrics(dir)
        .unwrap()
        .into_iter()
        .filter(|l| phase.is_none_or(|p| l.phase == p))
        .map(|l| MetricsLine {
            tokens_per_second: 0.0,
            ..l
        })
        .collect();
    let files = m
        .files
        .into_iter()
        .filter(|(name, _)| phase.is_none_or(|p| name.starts_with(p)))
        .collect();
    (files, lines)
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    if !from.exists() {
        return; // killed before it made anything
    }
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

/// Runs the two training commands to completion (each resumes what is there) and validates.
fn complete(vq: &[String], prior: &[String], dir: &Path) {
    ok(&strs(vq));
    ok(&strs(prior));
    ok(&["inspect", dir.to_str().unwrap()]);
}

/// A directory just killed may be not yet loadable, but only for a reason it names: nothing
/// committed yet, the prior not trained yet, or weights newer than their manifest. Never
/// truncated data.
fn assert_loadable_or_named(dir: &Path) {
    let o = run(&["inspect", dir.to_str().unwrap()]);
    if o.status.success() {
        return;
    }
    let e = String::from_utf8_lossy(&o.stderr);
    let named = e.contains("manifest.json: No such file")
        || e.contains("the manifest records no trained prior")
        || (e.contains(".safetensors: its contents") && e.contains("interrupted"));
    assert!(
        named && !e.contains("truncated"),
        "inspect after a kill:\n{}",
        text(&o)
    );
}

/// When to kill a run: once it checkpointed `of_left` of the steps left to it, plus `extra`;
/// with `of_left` 0, `extra` after the start (during start-up).
struct Kill {
    phase: &'static str,
    /// Fraction of the steps left to let the run checkpoint before the kill.
    of_left: f64,
    /// Fraction of a step (or, with `of_left` 0, of the start-up) to wait after that.
    extra: f64,
}

/// Starts `args` and SIGKILLs it `extra` after its state file of `phase` in `dir` reached step
/// `target` (read from the file whenever its inode, size or modification time changes), or
/// `extra` after the start without a target; unless it finished first (then it must have
/// succeeded). Returns whether it was killed.
fn start_and_kill(
    args: &[String],
    dir: &Path,
    phase: &str,
    target: Option<u64>,
    extra: Duration,
) -> bool {
    use std::os::unix::fs::MetadataExt;
    let state = lmap_models::train::state_path(dir, phase);
    let signature = || {
        std::fs::metadata(&state)
            .map(|m| (m.ino(), m.len(), m.mtime(), m.mtime_nsec()))
            .ok()
    };
    let mut last = signature();
    let mut child = cmd(&strs(args))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut deadline = target.is_none().then(|| Instant::now() + extra);
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            let o = child.wait_with_output().unwrap();
            assert!(status.success(), "{args:?} failed:\n{}", text(&o));
            return false;
        }
        match (deadline, target) {
            (Some(d), _) if Instant::now() >= d => break,
            (None, Some(target)) => {
                let now = signature();
                if now.is_some() && now != last {
                    last = now;
                    // A file caught mid-write (only possible if writes were not atomic) is
                    // read again at its next change.
                    let step = lmap_models::train::state_step(dir, phase).ok().flatten();
                    if step.is_some_and(|s| s >= target) {
                        deadline = Some(Instant::now() + extra);
                    }
                }
            }
            _ => {}
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    true
}

#[test]
fn killed_anywhere_a_run_resumes_to_the_uninterrupted_result() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path());
    let (steps, every) = (40, 1);

    // The uninterrupted run, timed to place the kills inside a step: start-up (a run of 0
    // steps), then the cost of a step of each phase.
    let began = Instant::now();
    ok(&strs(&vqvae_args(
        &data,
        &tmp.path().join("empty"),
        0,
        every,
    )));
    let startup = began.elapsed();
    let reference = tmp.path().join("reference");
    let began = Instant::now();
    ok(&strs(&vqvae_args(&data, &reference, steps, every)));
    let vq_step = began.elapsed().saturating_sub(startup) / steps as u32;
    let began = Instant::now();
    ok(&strs(&prior_args(&data, &reference, steps, every)));
    let prior_step = began.elapsed().saturating_sub(startup) / steps as u32;
    ok(&["inspect", reference.to_str().unwrap()]);
    let want = outcome(&reference, None);
    assert_eq!(want.0.len(), 2, "the manifest records both weight files");

    // One directory killed again and again, each start resuming it: in start-up, and at
    // several points of a step: right as a checkpoint writes its state file (so in that write
    // or the weights and manifest writes that follow it), in the training step or evaluation,
    // in the next state write. Every step checkpoints.
    let crashed = tmp.path().join("crashed");
    let vq = vqvae_args(&data, &crashed, steps, every);
    let prior = prior_args(&data, &crashed, steps, every);
    let kill = |phase, of_left, extra| Kill {
        phase,
        of_left,
        extra,
    };
    let plan = [
        kill("vqvae", 0.0, 0.6),
        kill("vqvae", 0.25, 0.0),
        kill("vqvae", 0.3, 0.5),
        kill("vqvae", 0.3, 0.0),
        kill("vqvae", 0.4, 0.9),
        kill("vqvae", 0.5, 0.0),
        kill("prior", 0.0, 0.9),
        kill("prior", 0.3, 0.0),
        kill("prior", 0.4, 0.5),
        kill("prior", 0.5, 0.0),
    ];
    let mut kills = 0;
    for (i, k) in plan.iter().enumerate() {
        if k.phase == "prior" && plan[i - 1].phase == "vqvae" {
            ok(&strs(&vq));
        }
        let (args, per_step) = if k.phase == "vqvae" {
            (&vq, vq_step)
        } else {
            (&prior, prior_step)
        };
        let done = lmap_models::train::state_step(&crashed, k.phase)
            .unwrap()
            .unwrap_or(0);
        let commits = (k.of_left * (steps - done) as f64).round() as u64;
        let (target, extra) = if k.of_left == 0.0 {
            (None, startup.mul_f64(k.extra))
        } else if commits == 0 || done + commits >= steps {
            continue; // an earlier kill landed late: too little left of this phase
        } else {
            (Some(done + commits), per_step.mul_f64(k.extra))
        };
        // A run that finishes before its kill (a loaded machine's timing) would leave the phase
        // complete and every later kill of it nothing to land in: put the directory back as it
        // was and try again, sooner.
        let before = tmp.path().join("before-kill");
        let mut landed = false;
        for attempt in 0..3 {
            let _ = std::fs::remove_dir_all(&before);
            copy_dir(&crashed, &before);
            if start_and_kill(args, &crashed, k.phase, target, extra / (1 << attempt)) {
                landed = true;
                break;
            }
            std::fs::remove_dir_all(&crashed).unwrap();
            copy_dir(&before, &crashed);
        }
        if !landed {
            continue;
        }
        kills += 1;
        assert_loadable_or_named(&crashed);
        // From exactly this state, running the same command again completes the phase to
        // bit-identical weights and the same metrics, each step logged once.
        let copy = tmp.path().join(format!("resumed-{i}"));
        copy_dir(&crashed, &copy);
        let what = format!(
            "resumed after kill {i} ({} at step {done} + {commits})",
            k.phase
        );
        if k.phase == "vqvae" {
            ok(&strs(&vqvae_args(&data, &copy, steps, every)));
            let m = read_manifest(&copy).unwrap();
            verify_file(&copy, &m, VQVAE_FILE).unwrap_or_else(|e| panic!("{what}: {e}"));
            let (mut vs, _) = new_vqvae(&m, Device::Cpu);
            load_tensors(&mut vs, &copy.join(VQVAE_FILE)).unwrap_or_else(|e| panic!("{what}: {e}"));
        } else {
            ok(&strs(&prior_args(&data, &copy, steps, every)));
            Checkpoint::load(&copy, Device::Cpu).unwrap_or_else(|e| panic!("{what}: {e}"));
        }
        let phase = Some(k.phase);
        assert_eq!(outcome(&copy, phase), outcome(&reference, phase), "{what}");
        std::fs::remove_dir_all(&copy).unwrap();
    }
    // Timing decides where in a step each kill lands, never what is asserted.
    assert!(
        kills * 10 >= plan.len() * 7,
        "only {kills} of {} runs were killed before they finished",
        plan.len()
    );
    complete(&vq, &prior, &crashed);
    assert_eq!(outcome(&crashed, None), want, "after {kills} kills");
}

#[test]
fn a_resumed_runs_wall_clock_and_cpu_time_count_every_invocation() {
    // The equal-compute baselines get the recorded wall-clock as their budget: a resumed run
    // that recorded only its last invocation would hand them a fraction of its training.
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path());
    let dir = tmp.path().join("ckpt");
    let times = || {
        let r = read_manifest(&dir).unwrap().vqvae.unwrap();
        (r.wall_seconds, r.cpu_seconds)
    };
    ok(&strs(&vqvae_args(&data, &dir, 30, 10)));
    let thirty = times();
    // One more step in a second invocation: its own time is a small part of the 30 steps'.
    ok(&strs(&vqvae_args(&data, &dir, 31, 10)));
    let resumed = times();
    assert!(
        thirty.0 > 0.0 && resumed.0 > thirty.0,
        "wall_seconds: {} after 30 steps, {} after resuming to 31",
        thirty.0,
        resumed.0
    );
    assert!(
        thirty.1 > 0.0 && resumed.1 > thirty.1,
        "cpu_seconds: {} after 30 steps, {} after resuming to 31",
        thirty.1,
        resumed.1
    );
}

#[test]
fn metrics_are_logged_once_per_step_and_the_served_weights_have_the_best_validation_loss() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path());
    let dir = tmp.path().join("ckpt");
    // Interrupted at 30 steps, then resumed to 60: the log continues without repeats.
    ok(&strs(&vqvae_args(&data, &dir, 30, 25)));
    let vq = vqvae_args(&data, &dir, 60, 25);
    ok(&strs(&vq));
    ok(&strs(&prior_args(&data, &dir, 60, 25)));

    let lines = read_metrics(&dir).unwrap();
    for phase in ["vqvae", "prior"] {
        let steps: Vec<u64> = lines
            .iter()
            .filter(|l| l.phase == phase)
            .map(|l| l.step)
            .collect();
        // Logged every 50 steps, at every evaluation (every 10) and at the last step.
        assert_eq!(
            steps,
            vec![10, 20, 30, 40, 50, 60],
            "{phase} steps in metrics.jsonl"
        );
        for l in lines.iter().filter(|l| l.phase == phase) {
            assert!(l.tokens_per_second > 0.0, "{l:?}");
            let val = l.val.as_ref().expect("evaluated at every logged step here");
            let key = if phase == "vqvae" {
                "total"
            } else {
                "cross_entropy"
            };
            assert!(l.train[key].is_finite() && val[key].is_finite(), "{l:?}");
        }
    }
    let vq_line = lines.iter().find(|l| l.phase == "vqvae").unwrap();
    for k in ["total", "reconstruction", "perplexity", "grad_norm"] {
        assert!(vq_line.train.contains_key(k), "train.{k} in {vq_line:?}");
    }
    assert!(vq_line.val.as_ref().unwrap().contains_key("reconstruction"));

    // The manifest's best step is the lowest validation loss of the log.
    let m: Manifest = read_manifest(&dir).unwrap();
    for (phase, v) in [
        ("vqvae", m.vqvae_validation.as_ref().unwrap()),
        ("prior", m.prior_validation.as_ref().unwrap()),
    ] {
        let best = v.best.as_ref().unwrap();
        let (step, loss) = lines
            .iter()
            .filter(|l| l.phase == phase)
            .map(|l| (l.step, l.val.as_ref().unwrap()[&v.metric]))
            .fold((0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a });
        assert_eq!((best.step, best.losses[&v.metric]), (step, loss), "{phase}");
        assert_eq!(v.last.as_ref().unwrap().step, 60);
    }
    assert_eq!(m.vqvae.as_ref().unwrap().steps, 60);

    // Both networks held out the same 10% of the trajectories.
    let v = m.vqvae_validation.as_ref().unwrap();
    assert_eq!(m.prior_validation.as_ref().unwrap().split, v.split);
    let raw = RawDataset::read_hdf5(&data, m.env.max_path_length).unwrap();
    let tokens = TokenDataset::new(&raw, &m.env).unwrap();
    let split = tokens.split(v.split.fraction, v.split.seed).unwrap();
    let n = tokens.trajectory_windows().len();
    assert_eq!(
        (v.split.fraction, v.split.seed, v.split.total_trajectories),
        (0.1, 3, n)
    );
    assert_eq!(v.split.trajectories, (0.1 * n as f64).round() as usize);
    assert_eq!(v.split.windows, split.validation.len());

    // The served VQ-VAE is the best step's: its validation loss, recomputed from the file on the
    // held-out windows, is the recorded best.
    let ckpt = Checkpoint::load(&dir, Device::Cpu).unwrap();
    let mut vqvae = ckpt.vqvae;
    let served = eval_vqvae(&mut vqvae, &tokens, &split.validation, &m.loss)["total"];
    let best = v.best.as_ref().unwrap().losses["total"];
    assert!(
        (served - best).abs() <= 1e-5 * best.abs(),
        "served weights score {served}, the best validation step {best}"
    );

    // The plot: a PNG of the asked size with the training (blue) and validation (green)
    // curves and text on it.
    let png_path = tmp.path().join("curves.png");
    ok(&[
        "plot",
        dir.to_str().unwrap(),
        "--out",
        png_path.to_str().unwrap(),
    ]);
    let decoder = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(&png_path).unwrap(),
    ));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!((info.width, info.height), (1200, 800));
    assert_eq!(info.color_type, png::ColorType::Rgb);
    let count = |c: [u8; 3]| buf.chunks(3).filter(|p| *p == c).count();
    assert!(count([31, 119, 180]) > 500, "training curves drawn");
    assert!(count([44, 160, 44]) > 100, "validation curves drawn");
    assert!(count([20, 20, 20]) > 2000, "titles and tick labels drawn");

    let e = err(&["plot", tmp.path().to_str().unwrap(), "--out", "/dev/null"]);
    assert!(e.contains("metrics.jsonl: no logged steps"), "{e}");
}

#[test]
fn the_return_expectile_is_recorded_checked_and_kept_on_resume() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path());
    let out = tmp.path().join("upper");
    let with = |tau: &str, steps: u64| {
        let mut a = vqvae_args(&data, &out, steps, 10);
        a.push(format!("--return-expectile={tau}"));
        a
    };
    for bad in ["1", "0", "-0.2", "NaN"] {
        let e = err(&strs(&with(bad, 10)));
        assert!(e.contains("--return-expectile"), "{bad}: {e}");
    }
    assert!(
        !out.join(MANIFEST_FILE).exists(),
        "a refused run wrote nothing"
    );
    ok(&strs(&with("0.8", 10)));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join(MANIFEST_FILE)).unwrap()).unwrap();
    assert_eq!(manifest["loss"]["return_expectile"], 0.8);
    // Resuming with other loss settings would train one model on two objectives.
    let e = err(&strs(&with("0.5", 20)));
    assert!(e.contains("other loss settings"), "{e}");
    ok(&strs(&with("0.8", 20)));
}

#[test]
fn incomplete_training_state_is_an_error_that_names_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path());
    let done = tmp.path().join("done");
    ok(&strs(&vqvae_args(&data, &done, 20, 10)));
    ok(&strs(&prior_args(&data, &done, 20, 10)));
    let fresh = |name: &str| {
        let d = tmp.path().join(name);
        copy_dir(&done, &d);
        d
    };

    // The optimizer state gone: training on would restart silently; it must not.
    let d = fresh("no-state");
    std::fs::remove_file(d.join("train-state/vqvae.safetensors")).unwrap();
    let e = err(&strs(&vqvae_args(&data, &d, 30, 10)));
    assert!(
        e.contains("train-state/vqvae.safetensors: missing") && e.contains("20 vqvae steps"),
        "{e}"
    );

    // A damaged state file (not something an interrupted write leaves, but a disk can).
    let d = fresh("cut-state");
    let p = d.join("train-state/prior.safetensors");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    let e = err(&strs(&prior_args(&data, &d, 30, 10)));
    assert!(
        e.contains("train-state/prior.safetensors") && e.contains("truncated"),
        "{e}"
    );

    // Served weights that are not the ones the manifest recorded.
    let d = fresh("other-weights");
    let p = d.join(VQVAE_FILE);
    let mut bytes = std::fs::read(&p).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x01;
    std::fs::write(&p, &bytes).unwrap();
    let e = err(&["inspect", d.to_str().unwrap()]);
    assert!(
        e.contains("vqvae.safetensors: its contents") && e.contains("manifest.json records"),
        "{e}"
    );
    let e = err(&strs(&prior_args(&data, &d, 30, 10)));
    assert!(e.contains("vqvae.safetensors: its contents"), "{e}");

    // A leftover temporary file of an interrupted write is never read, and resuming removes it.
    let d = fresh("leftover");
    let junk = d.join(format!(".{PRIOR_FILE}.partial"));
    std::fs::write(&junk, b"half a file").unwrap();
    let o = ok(&["inspect", d.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("interrupted write"));
    let o = ok(&strs(&prior_args(&data, &d, 30, 10)));
    assert!(String::from_utf8_lossy(&o.stderr).contains("removing .prior.safetensors.partial"));
    assert!(!junk.exists());
    assert_eq!(read_manifest(&d).unwrap().prior.unwrap().steps, 30);

    // A resumed run keeps its split: a different --val-fraction would train on held-out data.
    let d = fresh("other-split");
    let mut args = vqvae_args(&data, &d, 30, 10);
    let i = args.iter().position(|a| a == "--val-fraction").unwrap();
    args[i + 1] = "0.2".into();
    let e = err(&strs(&args));
    assert!(
        e.contains("val_fraction: 0.2") && e.contains("holds out 0.1"),
        "{e}"
    );
}

#[test]
fn the_split_holds_out_whole_trajectories_and_batches_never_draw_from_them() {
    let raw = lmap_models::synthetic::point_mass(3_000, 60, 5);
    let env = lmap_models::EnvConfig::for_env(ENV).unwrap();
    let data = TokenDataset::new(&raw, &env).unwrap();
    let trajectories = data.trajectory_windows().to_vec();
    let split = data.split(0.2, 9).unwrap();
    assert_eq!(split.total_trajectories, trajectories.len());
    assert_eq!(
        split.validation_trajectories.len(),
        (0.2 * trajectories.len() as f64).round() as usize
    );
    assert_eq!(split.train.len() + split.validation.len(), data.len());
    // Whole trajectories: every window of a held-out trajectory is held out, no other is.
    let mut held = vec![false; data.len()];
    for &t in &split.validation_trajectories {
        for w in trajectories[t].clone() {
            held[w] = true;
        }
    }
    let validation: Vec<usize> = (0..data.len()).filter(|&w| held[w]).collect();
    assert_eq!(split.validation, validation);
    // Seeded: the same seed picks the same trajectories, another seed others.
    assert_eq!(data.split(0.2, 9).unwrap(), split);
    assert_ne!(
        data.split(0.2, 10).unwrap().validation_trajectories,
        split.validation_trajectories
    );
    // Training batches come from the training windows only, and cover them.
    let mut seen = vec![false; data.len()];
    for step in 0..200 {
        for w in batch_windows(3, step, 64, &split.train) {
            assert!(!held[w], "step {step} drew held-out window {w}");
            seen[w] = true;
        }
    }
    let covered = split.train.iter().filter(|&&w| seen[w]).count();
    assert!(
        covered * 10 > split.train.len() * 9,
        "{covered} of {}",
        split.train.len()
    );
    // No split: every window trains.
    let none = data.split(0.0, 9).unwrap();
    assert!(none.validation.is_empty());
    assert_eq!(none.train, (0..data.len()).collect::<Vec<_>>());
    assert!(data.split(1.0, 9).is_err());
}

fn ensemble_args(data: &Path, ckpt: &Path, heads: usize, steps: u64) -> Vec<String> {
    let flags = [
        ("ckpt", path(ckpt)),
        ("heads", heads.to_string()),
        ("steps", steps.to_string()),
    ];
    train_args("ensemble", data, &flags)
}

/// The tensors of a VarStore whose names start with `prefix`, by name.
fn tensors_under(vs: &tch::nn::VarStore, prefix: &str) -> BTreeMap<String, tch::Tensor> {
    vs.variables()
        .into_iter()
        .filter(|(n, _)| n.starts_with(prefix))
        .collect()
}

#[test]
fn a_decoder_ensemble_shares_the_codebook_resumes_head_by_head_and_serves_its_spread() {
    use lmap_models::ensemble::ENSEMBLE_FILE;
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path());
    let dir = tmp.path().join("ckpt");
    complete(
        &vqvae_args(&data, &dir, 30, 10),
        &prior_args(&data, &dir, 30, 10),
        &dir,
    );
    let ck = dir.display().to_string();
    // Without an ensemble the manifest cannot ask for the measure.
    let e = err(&[
        "planner-defaults",
        "--ckpt",
        &ck,
        "support_measure=ensemble",
    ]);
    assert!(e.contains("planner.support_measure"), "{e}");

    ok(&strs(&ensemble_args(&data, &dir, 2, 20)));
    assert_eq!(
        read_manifest(&dir).unwrap().ensemble.unwrap().extra_heads,
        1
    );
    let first = Checkpoint::load(&dir, Device::Cpu).unwrap();
    let head1: Vec<(String, tch::Tensor)> = tensors_under(&first.heads[0].vs, "decoder.")
        .into_iter()
        .collect();
    // Resumed to three decoders: head 1 is kept as it was, head 2 is new.
    ok(&strs(&ensemble_args(&data, &dir, 3, 20)));
    let ckpt = Checkpoint::load(&dir, Device::Cpu).unwrap();
    assert_eq!(ckpt.heads.len(), 2);
    let again = tensors_under(&ckpt.heads[0].vs, "decoder.");
    for (name, t) in &head1 {
        assert!(t.equal(&again[name]), "head 1's {name} changed on resuming");
    }
    // Every head encodes with the VQ-VAE's own encoder and codebook; each decoder is its own.
    let main_other = tensors_under(&ckpt.vqvae_vs, "");
    for h in &ckpt.heads {
        for (name, t) in tensors_under(&h.vs, "") {
            let same = t.equal(&main_other[&name]);
            assert_eq!(same, !name.starts_with("decoder."), "{name}");
        }
    }
    // Other settings than the heads were trained with are refused, naming them.
    let mut other = ensemble_args(&data, &dir, 4, 20);
    let at = other.iter().position(|a| a == "--steps").unwrap();
    other[at + 1] = "25".into();
    let e = err(&strs(&other));
    assert!(e.contains("steps 20"), "{e}");

    // The engine's spread is the standard deviation of R̂0 over the three decoders, as the
    // reference networks compute it.
    let obs = ckpt.manifest.shape.obs_dim;
    let states: Vec<f32> = (0..6 * obs).map(|i| (i as f32 * 0.37).sin()).collect();
    let codes: Vec<u32> = vec![0, 1, 2, 3, 4, 5];
    let s = tch::Tensor::from_slice(&states).view([6, obs as i64]);
    let c =
        tch::Tensor::from_slice(&codes.iter().map(|&x| x as i64).collect::<Vec<_>>()).view([6, 1]);
    let r0 = |v: &lmap_models::vqvae::VqVae| -> Vec<f64> {
        let out = tch::no_grad(|| v.decode_codes(&s, &c));
        Vec::<f64>::try_from(out.select(1, 0).select(1, 0).to_kind(tch::Kind::Double)).unwrap()
    };
    let per: Vec<Vec<f64>> = std::iter::once(r0(&ckpt.vqvae))
        .chain(ckpt.heads.iter().map(|h| r0(&h.vqvae)))
        .collect();
    let model = lmap_models::InferenceModel::new(ckpt);
    assert_eq!(model.decoder_heads(), 3);
    // Only when asked: a plain decode runs the VQ-VAE's own decoder alone, the spread every head.
    let tokens = || model.counters().decoder_tokens;
    let t0 = tokens();
    let plain = model.decode(&states, &codes, None).unwrap();
    let t1 = tokens();
    let d = model.decode_with_spread(&states, &codes, None).unwrap();
    assert!(plain.r0_spread.is_empty());
    assert_eq!(plain.r0, d.r0);
    assert_eq!(
        tokens() - t1,
        3 * (t1 - t0),
        "the spread runs each of the 3 decoders once"
    );
    assert_eq!(d.r0_spread.len(), 6);
    for i in 0..6 {
        let mean = per.iter().map(|v| v[i]).sum::<f64>() / 3.0;
        let sd = (per.iter().map(|v| (v[i] - mean).powi(2)).sum::<f64>() / 3.0).sqrt();
        assert!(sd > 1e-4, "the heads agree exactly at row {i}: {sd}");
        assert!(
            (d.r0_spread[i] as f64 - sd).abs() < 1e-4 + 1e-3 * sd,
            "row {i}: {} vs {sd}",
            d.r0_spread[i]
        );
    }
    // Now the manifest may ask for it.
    ok(&[
        "planner-defaults",
        "--ckpt",
        &ck,
        "support_measure=ensemble",
        "support_penalty=1",
    ]);
    Checkpoint::load(&dir, Device::Cpu).unwrap();

    // A changed byte of the ensemble file is caught by its digest, naming the file.
    let path = dir.join(ENSEMBLE_FILE);
    let mut bytes = std::fs::read(&path).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&path, bytes).unwrap();
    let e = Checkpoint::load(&dir, Device::Cpu).unwrap_err().to_string();
    assert!(e.contains(ENSEMBLE_FILE), "{e}");
}

/// `lmap-train inspect DIR | head`: the reader leaves before the output ends, and the tool ends as
/// Unix tools do (by SIGPIPE), not with a panic.
fn fit_args(data: &Path, ckpt: &Path, out: &Path, expectile: &str, warmup: &str) -> Vec<String> {
    let flags = [
        ("ckpt", path(ckpt)),
        ("steps", "40".into()),
        ("out", path(out)),
        ("expectile", expectile.into()),
        ("warmup-steps", warmup.into()),
    ];
    train_args("fit-returns", data, &flags)
}

#[test]
fn refitted_returns_change_only_the_decoder_into_a_new_checkpoint_that_names_its_source() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path());
    let dir = tmp.path().join("ckpt");
    complete(
        &vqvae_args(&data, &dir, 30, 10),
        &prior_args(&data, &dir, 30, 10),
        &dir,
    );
    let out = tmp.path().join("fitted");
    ok(&strs(&fit_args(&data, &dir, &out, "0.9", "10")));
    let source = Checkpoint::load(&dir, Device::Cpu).unwrap();
    let fitted = Checkpoint::load(&out, Device::Cpu).unwrap();
    let record = fitted.manifest.fitted_returns.clone().unwrap();
    assert_eq!(record.source_digest, source.digest().unwrap());
    assert_eq!((record.fit.expectile, record.fit.warmup_steps), (0.9, 10));
    assert_eq!(record.training.steps, 40);
    assert!(record.training.cpu_seconds > 0.0);
    assert!(record.mean_target_lift.is_finite());
    assert!(record.validation_after["returns"].is_finite());
    // The encoder and codebook (so every code) and the prior are the source's; the decoder is not.
    let before = tensors_under(&source.vqvae_vs, "");
    let mut decoder_moved = false;
    for (name, t) in tensors_under(&fitted.vqvae_vs, "") {
        let same = t.equal(&before[&name]);
        if name.starts_with("decoder.") {
            decoder_moved |= !same;
        } else {
            assert!(same, "{name} changed");
        }
    }
    assert!(decoder_moved, "no decoder tensor changed");
    assert_eq!(
        std::fs::read(dir.join(PRIOR_FILE)).unwrap(),
        std::fs::read(out.join(PRIOR_FILE)).unwrap()
    );
    let shown = text(&ok(&["inspect", out.to_str().unwrap()]));
    assert!(shown.contains("fitted      returns refitted"), "{shown}");

    // A checkpoint is never overwritten, a refit is not refitted, and bad settings are named.
    let e = err(&strs(&fit_args(&data, &dir, &out, "0.9", "10")));
    assert!(e.contains("already holds a checkpoint"), "{e}");
    let again = tmp.path().join("again");
    let e = err(&strs(&fit_args(&data, &out, &again, "0.9", "10")));
    assert!(e.contains("fitted_returns"), "{e}");
    let e = err(&strs(&fit_args(&data, &dir, &again, "1", "10")));
    assert!(e.contains("expectile: 1"), "{e}");
    let e = err(&strs(&fit_args(&data, &dir, &again, "0.7", "40")));
    assert!(e.contains("warmup_steps: 40"), "{e}");
    assert!(!again.join(MANIFEST_FILE).exists());
}

#[test]
fn a_refit_of_a_source_without_a_validation_split_is_measured_on_its_training_windows() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path());
    let dir = tmp.path().join("ckpt");
    let mut vqvae = vqvae_args(&data, &dir, 20, 10);
    let i = vqvae.iter().position(|a| a == "--val-fraction").unwrap();
    vqvae[i + 1] = "0".into();
    complete(&vqvae, &prior_args(&data, &dir, 20, 10), &dir);
    let out = tmp.path().join("fitted");
    ok(&strs(&fit_args(&data, &dir, &out, "0.9", "10")));
    let record = Checkpoint::load(&out, Device::Cpu)
        .unwrap()
        .manifest
        .fitted_returns
        .unwrap();
    for losses in [&record.validation_before, &record.validation_after] {
        assert!(
            losses["returns"].is_finite() && losses["returns"] > 0.0,
            "{losses:?}"
        );
    }
}

#[test]
fn inspect_into_a_pipe_whose_reader_left_ends_quietly() {
    use std::os::unix::process::ExitStatusExt;
    let zoo = Path::new(env!("CARGO_MANIFEST_DIR")).join("zoo/hopper-mod");
    let mut child = cmd(&["inspect", zoo.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("lmap-train starts");
    drop(child.stdout.take()); // the reader is gone before the first line
    let o = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!stderr.contains("panicked"), "{}", text(&o));
    assert_eq!(o.status.signal(), Some(libc::SIGPIPE), "{}", text(&o));
}
