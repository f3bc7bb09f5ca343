//! lmap-load: loopback load benchmark of the planning service. Starts the server in-process
//! (real tonic over 127.0.0.1, the given checkpoint) once with cross-episode batching and once
//! without (`max_batch_rows = 0`), and for each concurrency drives that many episodes, each in
//! its own task calling Act back to back with a fixed budget and iteration cap. Prints
//! decisions/s, iterations/s, Act latency p50/p99, the mean merged forward pass (rows and
//! searches), the budget-cut rate and the deadline-overrun rate (latency > budget), and the
//! batching/no-batching throughput ratio per concurrency.
//!
//! Each thread count of `--planner-threads` (default: 1, the old single-thread path, and the
//! server's default, one per CPU) is a server of its own, run with and without batching in the
//! same process; the ratios of each pool to one thread are printed beside the table.
//!
//! `--heavy N` adds N heavy episodes to every cell (`codes_per_state` 128, `outcome_samples` 64,
//! a 10 s budget: legal requests that want far more work than the others); the table's rows are
//! then the normal episodes', and a second table gives the heavy ones', so that one can see
//! whether heavy requests starve the rest.
//!
//! Observations are drawn around the checkpoint's observation mean (no environment), so every
//! decision starts a cold tree.
//!
//! The load generator (the episodes' tasks and their gRPC client) runs on a runtime of its own,
//! on threads named `load-client`, so that each cell can say what CPU it took beside the planner
//! threads' and the server's (per-thread times from /proc/self/task: Linux).

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Parser;
use lmap_server::config::ServerConfig;
use lmap_server::metrics as m;
use lmap_server::proto::planner_client::PlannerClient;
use lmap_server::proto::{self};
use lmap_server::server::{self, Backend};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::sync::Mutex;

#[derive(Parser, Debug)]
#[command(name = "lmap-load", about = "Loopback load benchmark of lmap-server")]
struct Args {
    /// Checkpoint directory.
    #[arg(long)]
    checkpoint: std::path::PathBuf,
    /// Concurrent episodes (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "1,4,16,64")]
    episodes: Vec<usize>,
    /// Act budget, milliseconds.
    #[arg(long, default_value_t = 200)]
    budget_ms: u32,
    /// Iteration cap per decision.
    #[arg(long, default_value_t = 50)]
    iterations: u32,
    /// Seconds per cell.
    #[arg(long, default_value_t = 4.0)]
    seconds: f64,
    /// Rows per merged forward pass with batching on.
    #[arg(long, default_value_t = 256)]
    max_batch_rows: u32,
    /// Batch wait, microseconds, with batching on.
    #[arg(long, default_value_t = 200)]
    max_wait_us: u64,
    /// Heavy episodes added to every cell (see the module docs).
    #[arg(long, default_value_t = 0)]
    heavy: usize,
    /// The heavy episodes' budget, milliseconds.
    #[arg(long, default_value_t = 10_000)]
    heavy_budget_ms: u32,
    /// Planner thread counts to compare, each a server of its own (comma-separated) [default:
    /// 1 and the server's default, one per CPU].
    #[arg(long, value_delimiter = ',')]
    planner_threads: Vec<u32>,
}

/// What one episode's task asks for.
#[derive(Debug, Clone)]
struct Load {
    budget_ms: u32,
    iterations: u32,
    overrides: Option<proto::PlannerSettings>,
}

#[derive(Debug, Clone, Default)]
struct Cell {
    decisions: usize,
    iterations: u64,
    secs: f64,
    lat: Vec<f64>,
    cut: usize,
    /// Decisions answered from the prior (`SearchStats.prior_fallback`).
    fallbacks: usize,
    over: usize,
    errors: usize,
    rows_per_pass: f64,
    searches_per_pass: f64,
    /// Decisions the server itself counted past their deadline (cut, late or none): the rest
    /// of the client-side overruns is transport and the client's own scheduling.
    server_over: f64,
    /// Error codes seen, with counts.
    codes: std::collections::BTreeMap<String, usize>,
    /// CPU seconds this cell took, by role.
    cpu: CpuSplit,
}

/// CPU seconds of this process's threads, by role.
#[derive(Debug, Clone, Copy, Default)]
struct CpuSplit {
    /// The planner threads (`lmap-planner-N`): searches and forward passes.
    planner: f64,
    /// The load generator's runtime (`load-client`): the episodes' tasks and their gRPC client.
    load: f64,
    /// Every other thread: the server's gRPC runtime, above all.
    server: f64,
}

/// Threads of the load generator's runtime.
const LOAD_THREAD: &str = "load-client";

impl CpuSplit {
    /// The CPU time of every live thread of this process so far (user + system).
    fn now() -> anyhow::Result<Self> {
        // SAFETY: sysconf has no preconditions.
        let tick = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
        let mut split = Self::default();
        for task in std::fs::read_dir("/proc/self/task").context("/proc/self/task")? {
            // A thread may end between the listing and the read: it no longer counts.
            let Ok(stat) = std::fs::read_to_string(task?.path().join("stat")) else {
                continue;
            };
            // `pid (comm) state ...`: comm may hold spaces and parentheses; utime and stime are
            // the 12th and 13th fields after it.
            let (Some(open), Some(close)) = (stat.find('('), stat.rfind(')')) else {
                continue;
            };
            let comm = &stat[open + 1..close];
            let fields: Vec<&str> = stat[close + 1..].split_whitespace().collect();
            let ticks = |i: usize| {
                fields
                    .get(i)
                    .and_then(|f| f.parse::<f64>().ok())
                    .unwrap_or(0.0)
            };
            let secs = (ticks(11) + ticks(12)) / tick;
            if comm.starts_with("lmap-planner") {
                split.planner += secs;
            } else if comm.starts_with(LOAD_THREAD) {
                split.load += secs;
            } else {
                split.server += secs;
            }
        }
        Ok(split)
    }

    fn since(self, before: Self) -> Self {
        Self {
            planner: self.planner - before.planner,
            load: self.load - before.load,
            server: self.server - before.server,
        }
    }

    fn total(self) -> f64 {
        self.planner + self.load + self.server
    }
}

fn pct(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    s[((s.len() - 1) as f64 * p).round() as usize]
}

fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .filter(|l| l.starts_with(name) && l[name.len()..].starts_with(['{', ' ']))
        .filter_map(|l| l.rsplit(' ').next().and_then(|v| v.parse::<f64>().ok()))
        .sum()
}

/// One episode per entry of `loads`, all at once, Act back to back until `until`; one [`Cell`]
/// per distinct entry of `group` (the index of each episode's group).
#[allow(clippy::too_many_arguments)]
/// The load generator: its runtime and its client of the server under test.
struct Driver {
    rt: tokio::runtime::Handle,
    client: PlannerClient<tonic::transport::Channel>,
}

async fn run_episodes(
    driver: &Driver,
    loads: &[(usize, Load)],
    groups: usize,
    seconds: f64,
    mean: &[f32],
    std: &[f32],
    tag: &str,
) -> anyhow::Result<Vec<Cell>> {
    let mut c = driver.client.clone();
    let mut ids = Vec::new();
    for (i, (_, load)) in loads.iter().enumerate() {
        let id = format!("{tag}-{}-{i}", loads.len());
        c.start_episode(proto::StartEpisodeRequest {
            episode_id: id.clone(),
            seed: Some(i as u64),
            default_budget_ms: None,
            overrides: load.overrides.clone(),
            model: String::new(),
        })
        .await?;
        ids.push(id);
    }
    let out = Arc::new(Mutex::new(vec![Cell::default(); groups]));
    let t0 = Instant::now();
    let until = t0 + Duration::from_secs_f64(seconds);
    let mut tasks = Vec::new();
    for (i, (id, (group, load))) in ids.iter().zip(loads).enumerate() {
        let mut c = driver.client.clone();
        let (id, out, group, load) = (id.clone(), out.clone(), *group, load.clone());
        let (mean, std) = (mean.to_vec(), std.to_vec());
        tasks.push(driver.rt.spawn(async move {
            let mut rng = ChaCha8Rng::seed_from_u64(1000 + i as u64);
            let mut local = Cell::default();
            while Instant::now() < until {
                let obs: Vec<f32> = mean
                    .iter()
                    .zip(&std)
                    .map(|(m, s)| m + s * (rng.random::<f32>() * 2.0 - 1.0))
                    .collect();
                let t = Instant::now();
                let r = c
                    .act(proto::ActRequest {
                        episode_id: id.clone(),
                        observation: obs,
                        budget_ms: Some(load.budget_ms),
                        max_iterations: Some(load.iterations),
                        execute_actions: Some(1),
                    })
                    .await;
                let dt = t.elapsed().as_secs_f64();
                match r {
                    Ok(a) => {
                        let a = a.into_inner();
                        let st = a.stats.unwrap_or_default();
                        local.decisions += 1;
                        local.iterations += st.iterations as u64;
                        local.lat.push(dt);
                        local.cut += st.budget_cut as usize;
                        local.fallbacks += st.prior_fallback as usize;
                        local.over += (dt > load.budget_ms as f64 / 1e3) as usize;
                    }
                    Err(e) => {
                        local.errors += 1;
                        *local.codes.entry(format!("{:?}", e.code())).or_default() += 1;
                    }
                }
            }
            let mut all = out.lock().await;
            let o = &mut all[group];
            o.decisions += local.decisions;
            o.iterations += local.iterations;
            o.lat.extend(local.lat);
            o.cut += local.cut;
            o.fallbacks += local.fallbacks;
            o.over += local.over;
            o.errors += local.errors;
            for (k, v) in local.codes {
                *o.codes.entry(k).or_default() += v;
            }
        }));
    }
    for t in tasks {
        t.await?;
    }
    let secs = t0.elapsed().as_secs_f64();
    for id in ids {
        let _ = c
            .end_episode(proto::EndEpisodeRequest { episode_id: id })
            .await;
    }
    let mut cells = out.lock().await.clone();
    for c in &mut cells {
        c.secs = secs;
    }
    Ok(cells)
}

/// `n` normal episodes (and the heavy ones): (normal, heavy) cells, with the merged passes'
/// mean rows and searches in the normal one.
async fn cell(
    driver: &Driver,
    n: usize,
    args: &Args,
    mean: &[f32],
    std: &[f32],
    handle: &metrics_exporter_prometheus::PrometheusHandle,
    tag: &str,
) -> anyhow::Result<(Cell, Cell)> {
    let normal = Load {
        budget_ms: args.budget_ms,
        iterations: args.iterations,
        overrides: None,
    };
    let heavy = Load {
        budget_ms: args.heavy_budget_ms,
        iterations: 100_000,
        overrides: Some(proto::PlannerSettings {
            codes_per_state: Some(128),
            outcome_samples: Some(64),
            ..Default::default()
        }),
    };
    let loads: Vec<(usize, Load)> = std::iter::repeat_n((0, normal), n)
        .chain(std::iter::repeat_n((1, heavy), args.heavy))
        .collect();
    let before = handle.render();
    let cpu = CpuSplit::now()?;
    let cells = run_episodes(driver, &loads, 2, args.seconds, mean, std, tag).await?;
    let cpu = CpuSplit::now()?.since(cpu);
    let after = handle.render();
    let d = |name: &str| metric(&after, name) - metric(&before, name);
    let (mut o, h) = (cells[0].clone(), cells[1].clone());
    let passes = d(&format!("{}_count", m::BATCH_ROWS));
    o.rows_per_pass = d(&format!("{}_sum", m::BATCH_ROWS)) / passes.max(1.0);
    o.searches_per_pass = d(&format!("{}_sum", m::BATCH_REQUESTS)) / passes.max(1.0);
    o.server_over = d(m::DEADLINE_OVERRUNS);
    o.cpu = cpu;
    Ok((o, h))
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let handle = m::install().context("metrics recorder")?;
    // The load generator's own runtime, so that its CPU is told apart from the server's.
    let load_rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name(LOAD_THREAD)
        .enable_all()
        .build()
        .context("the load generator's runtime")?;
    let mut results = Vec::new();
    let mut heavy = Vec::new();
    let mut thread_counts = args.planner_threads.clone();
    if thread_counts.is_empty() {
        thread_counts = vec![1, lmap_server::config::default_planner_threads()];
    }
    thread_counts.dedup();
    for &threads in &thread_counts {
        for batching in [true, false] {
            let (r, h) = run_server(load_rt.handle(), &args, threads, batching, &handle).await?;
            results.extend(r);
            heavy.extend(h);
        }
    }
    println!(
        "budget {} ms, iteration cap {}, {} s per cell, max_batch_rows {} (on) / 0 (off), max_wait {} us, planner threads {:?}",
        args.budget_ms, args.iterations, args.seconds, args.max_batch_rows, args.max_wait_us, thread_counts
    );
    if args.heavy > 0 {
        println!(
            "each cell also runs {} heavy episodes (codes_per_state 128, outcome_samples 64, budget {} ms); the first table is the normal episodes'",
            args.heavy, args.heavy_budget_ms
        );
    }
    println!("CPU: cores busy during the cell (CPU seconds per second) in the planner threads, the server's other threads (gRPC) and the load generator; `load share`: the load generator's part of the process's CPU");
    println!("| threads | batching | episodes | decisions/s | iterations/s | p50 ms | p99 ms | rows/pass | searches/pass | budget-cut | prior fallback | overrun | server overrun | errors | CPU planner / server / load | load share |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for (t, b, n, c) in &results {
        let dn = c.decisions.max(1) as f64;
        println!(
            "| {} | {} | {} | {:.1} | {:.0} | {:.2} | {:.2} | {:.1} | {:.2} | {:.1}% | {:.1}% | {:.2}% | {:.2}% | {}{} | {:.2} / {:.2} / {:.2} | {:.1}% |",
            t,
            if *b { "on" } else { "off" },
            n,
            c.decisions as f64 / c.secs,
            c.iterations as f64 / c.secs,
            pct(&c.lat, 0.5) * 1e3,
            pct(&c.lat, 0.99) * 1e3,
            c.rows_per_pass,
            c.searches_per_pass,
            100.0 * c.cut as f64 / dn,
            100.0 * c.fallbacks as f64 / dn,
            100.0 * c.over as f64 / dn,
            100.0 * c.server_over / (dn + c.errors as f64),
            c.errors,
            if c.codes.is_empty() {
                String::new()
            } else {
                format!(" {:?}", c.codes)
            },
            c.cpu.planner / c.secs,
            c.cpu.server / c.secs,
            c.cpu.load / c.secs,
            100.0 * c.cpu.load / c.cpu.total().max(1e-9)
        );
    }
    if args.heavy > 0 {
        println!("heavy episodes:");
        println!("| threads | batching | beside normal episodes | decisions | mean iterations | p50 s | max s | overrun | errors |");
        println!("|---|---|---|---|---|---|---|---|---|");
        for (t, b, n, h) in &heavy {
            println!(
                "| {} | {} | {} | {} | {:.0} | {:.2} | {:.2} | {} | {} |",
                t,
                if *b { "on" } else { "off" },
                n,
                h.decisions,
                h.iterations as f64 / h.decisions.max(1) as f64,
                pct(&h.lat, 0.5),
                pct(&h.lat, 1.0),
                h.over,
                h.errors
            );
        }
    }
    let get = |t: u32, b: bool, n: usize| {
        results
            .iter()
            .find(|(tt, bb, nn, _)| *tt == t && *bb == b && *nn == n)
            .map(|(_, _, _, c)| (c.decisions as f64 / c.secs, c.iterations as f64 / c.secs))
    };
    for &n in &args.episodes {
        for &t in &thread_counts {
            if let (Some(on), Some(off)) = (get(t, true, n), get(t, false, n)) {
                println!(
                    "episodes {n}, {t} threads: batching/no-batching = {:.2} (decisions), {:.2} (iterations)",
                    on.0 / off.0.max(1e-9),
                    on.1 / off.1.max(1e-9)
                );
            }
            if t != 1 {
                if let (Some(pool), Some(one)) = (get(t, true, n), get(1, true, n)) {
                    println!(
                        "episodes {n}, batching on: {t} threads / 1 thread = {:.2} (decisions), {:.2} (iterations)",
                        pool.0 / one.0.max(1e-9),
                        pool.1 / one.1.max(1e-9)
                    );
                }
            }
        }
    }
    // Dropping a runtime inside another's async context panics.
    load_rt.shutdown_background();
    Ok(())
}

/// Cells by planner threads, batching and episodes.
type Cells = Vec<(u32, bool, usize, Cell)>;

/// One server (`threads` planner threads, batching on or off) driven at every concurrency.
async fn run_server(
    load_rt: &tokio::runtime::Handle,
    args: &Args,
    threads: u32,
    batching: bool,
    handle: &metrics_exporter_prometheus::PrometheusHandle,
) -> anyhow::Result<(Cells, Cells)> {
    let backend = Backend::from_checkpoint(&args.checkpoint)?;
    let norm = backend
        .normalizer
        .clone()
        .context("checkpoint normalizer")?;
    let mut cfg = ServerConfig {
        checkpoint: Some(args.checkpoint.clone()),
        listen: "127.0.0.1:0".parse()?,
        ..ServerConfig::default()
    };
    cfg.executor.planner_threads = threads;
    cfg.executor.max_batch_rows = if batching { args.max_batch_rows } else { 0 };
    cfg.executor.max_wait_us = if batching { args.max_wait_us } else { 0 };
    cfg.limits.max_budget_ms = cfg
        .limits
        .max_budget_ms
        .max(args.budget_ms)
        .max(args.heavy_budget_ms);
    let running = server::spawn(cfg, backend).await?;
    running.ready().await;
    // Connected from the load generator's runtime: the channel's connection task runs there.
    let endpoint = tonic::transport::Channel::from_shared(format!("http://{}", running.addr))?;
    let ch = load_rt
        .spawn(async move { endpoint.connect().await })
        .await??;
    let driver = Driver {
        rt: load_rt.clone(),
        client: PlannerClient::new(ch),
    };
    let tag = if batching { "on" } else { "off" };
    let (mut results, mut heavy) = (Vec::new(), Vec::new());
    for &n in &args.episodes {
        let (c, h) = cell(&driver, n, args, &norm.mean, &norm.std, handle, tag).await?;
        eprintln!(
            "{threads} threads, batching {tag:>3}, episodes {n:>3}: {:.1} decisions/s",
            c.decisions as f64 / c.secs
        );
        results.push((threads, batching, n, c));
        heavy.push((threads, batching, n, h));
    }
    running.stop().await?;
    Ok((results, heavy))
}
