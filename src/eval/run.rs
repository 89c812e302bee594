//! One evaluation run: a suite's task sets, each in several seeded orders (one continual
//! stream per order, each from a fresh agent), optionally the 15-phase re-evaluation of
//! Table 4, recorded as JSON + Markdown + SVG under `eval/results/<suite>/`; and batches of
//! runs whose streams share a pool of threads (`--parallel`, `--batch`) under a deadline.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::agent::{Agent, FastDownwardAgent, PlannerAgent, RuntimeAgent};
use super::drive::{Episode, closed_loop, drop_facts, open_loop};
use super::metrics::{self, MeanStd, Metrics, PhaseMetrics, TaskRecord};
use super::optimal::{OPTIMAL_FILE, Optimal};
use super::suite::{Loop, SPLIT_FILE, Suite, VhSplit};
use super::{EvalError, report};
use crate::decode::{Ablation, Mode};
use crate::pddl::{Domain, GroundTask, Problem};
use crate::planner;
use crate::runtime::RuntimeOptions;

/// Which agent to evaluate.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(rename_all = "kebab-case")]
pub enum AgentSpec {
    /// NeSyPr's runtime on a bundle: an ablation of contrastive planning (`full` is the
    /// paper's), a decoding constraint, optionally without the procedure-book or without
    /// the memory module (the base LM); or, `memoryless`, greedy plans of an adapter
    /// bundle (the fine-tuned baseline without memory, docs/memory.md).
    Nesypr {
        bundle: PathBuf,
        ablation: String,
        constrain: String,
        without_book: bool,
        without_memory: bool,
        #[serde(default)]
        memoryless: bool,
        threads: usize,
        max_plan_tokens: usize,
        /// Tokens a task's part of the prompt may have (VirtualHome's need up to ~3000).
        #[serde(default = "task_tokens")]
        max_task_tokens: usize,
        /// Where the model runs: `cpu` (our kernels) or `cuda[:N]` (docs/device.md).
        #[serde(default = "cpu")]
        device: String,
        /// The GPU path's weight type (f16, bf16, f32).
        #[serde(default = "f16")]
        dtype: String,
        /// Draft tokens per decoding pass (none: the device's default; runs recorded
        /// before drafts lack it and ran none).
        #[serde(default)]
        max_draft: Option<usize>,
    },
    /// The symbolic planner: satisficing (lazy GBFS, h_FF) or optimal (A*, LM-cut),
    /// within `timeout_s` per plan.
    Planner {
        optimal: bool,
        timeout_s: Option<f64>,
    },
    /// Fast Downward, lama-first, within `timeout_s` per plan (`agent::FastDownwardAgent`).
    FastDownward { timeout_s: Option<f64> },
}

impl AgentSpec {
    /// The configuration's name in file names and tables.
    pub fn label(&self) -> String {
        match self {
            AgentSpec::Nesypr {
                ablation,
                constrain,
                without_book,
                without_memory,
                memoryless,
                ..
            } => {
                let mut s = if *without_memory {
                    "base".to_string()
                } else if *memoryless {
                    "memoryless".to_string()
                } else if *without_book {
                    "without-book".to_string()
                } else {
                    ablation.clone()
                };
                if constrain != "none" {
                    s = format!("{s}-{constrain}");
                }
                s
            }
            AgentSpec::Planner { optimal, timeout_s } => {
                let mut s = String::from(if *optimal {
                    "planner-optimal"
                } else {
                    "planner"
                });
                if let Some(t) = timeout_s {
                    s.push_str(&format!("-{t}s"));
                }
                s
            }
            AgentSpec::FastDownward { timeout_s } => match timeout_s {
                Some(t) => format!("fast-downward-{t}s"),
                None => "fast-downward".into(),
            },
        }
    }

    fn build(&self, mode: Loop) -> Result<Box<dyn Agent>, EvalError> {
        match self {
            AgentSpec::Nesypr {
                bundle,
                ablation,
                constrain,
                without_book,
                without_memory,
                memoryless,
                threads,
                max_plan_tokens,
                max_task_tokens,
                device,
                dtype,
                max_draft,
            } => {
                let bad = |e: &dyn std::fmt::Display| EvalError::Agent(e.to_string());
                let adapter = crate::bundle::Manifest::read(bundle)
                    .map_err(|e| bad(&e))?
                    .memory
                    .is_adapter();
                if adapter != *memoryless {
                    return Err(EvalError::Agent(format!(
                        "{}: {}",
                        bundle.display(),
                        if adapter {
                            "an adapter bundle (the memory-less baseline) runs as --config \
                             memoryless only"
                        } else {
                            "--config memoryless needs an adapter bundle (kind = \"adapter\", \
                             models/NAME-adapter)"
                        }
                    )));
                }
                let opts = RuntimeOptions {
                    ablation: ablation.parse::<Ablation>().map_err(|e| bad(&e))?,
                    constrain: constrain.parse::<Mode>().map_err(|e| bad(&e))?,
                    without_book: *without_book,
                    without_memory: *without_memory,
                    threads: *threads,
                    max_plan_tokens: *max_plan_tokens,
                    max_task_tokens: *max_task_tokens,
                    // The closed loop executes one action per observation.
                    max_actions: (mode == Loop::Closed).then_some(1),
                    device: device.parse().map_err(|e| bad(&e))?,
                    device_dtype: dtype.parse().map_err(|e| bad(&e))?,
                    max_draft: *max_draft,
                    ..RuntimeOptions::default()
                };
                Ok(Box::new(RuntimeAgent::open(bundle, opts)?))
            }
            AgentSpec::Planner { optimal, timeout_s } => {
                let cfg = if *optimal {
                    planner::Config::optimal()
                } else {
                    planner::Config::satisficing()
                };
                Ok(Box::new(PlannerAgent::new(cfg, seconds(*timeout_s)?)))
            }
            AgentSpec::FastDownward { timeout_s } => {
                Ok(Box::new(FastDownwardAgent::new(seconds(*timeout_s)?)?))
            }
        }
    }
}

/// A time budget in seconds.
fn seconds(s: Option<f64>) -> Result<Option<Duration>, EvalError> {
    s.map(Duration::try_from_secs_f64)
        .transpose()
        .map_err(|e| EvalError::Agent(format!("timeout: {e}")))
}

/// What `nesypr eval` was asked to do.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalOptions {
    pub suite: String,
    pub agent: AgentSpec,
    /// Orders (seeds 0..n) per task set; `None`: the paper's (9 PDDLGym, 4 VirtualHome).
    pub orders: Option<usize>,
    /// Task sets to run; empty: all of the suite's.
    pub sets: Vec<String>,
    /// The first `limit` tasks of each order only.
    pub limit: Option<usize>,
    /// Fraction of observation facts removed before the agent sees a task (open loop).
    pub drop: f64,
    /// Phases of the CSR curve and of the continual analysis.
    pub phases: usize,
    /// Re-evaluate the tasks met so far after every phase (Table 4's FWT, BWT, FR, RR).
    pub continual: bool,
    /// Closed-loop step budget.
    pub step_budget: usize,
    /// Results folder (`eval/results`).
    pub out: PathBuf,
    /// The command line, for the record.
    pub command: String,
}

/// Where, when and on what a run was made.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Meta {
    pub machine: String,
    pub commit: String,
    pub date: String,
    pub command: String,
    pub wall_s: f64,
    /// /proc/loadavg at the start (other builds share the machine).
    pub load_at_start: String,
    /// Streams that ran at once (`--parallel`).
    #[serde(default = "one")]
    pub parallel: usize,
    /// The run's streams' wall times, summed: its cost when streams ran in parallel.
    #[serde(default)]
    pub stream_s: f64,
}

fn one() -> usize {
    1
}

fn task_tokens() -> usize {
    RuntimeOptions::default().max_task_tokens
}

fn cpu() -> String {
    "cpu".into()
}

fn f16() -> String {
    "f16".into()
}

/// One stream: one order of one task set.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Stream {
    pub seed: u64,
    pub metrics: Metrics,
    pub csr_by_phase: Vec<f64>,
    pub continual: Option<Vec<PhaseMetrics>>,
    pub records: Vec<TaskRecord>,
}

/// A task set over its orders.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SetResult {
    pub set: String,
    /// Tasks per stream.
    pub tasks: usize,
    /// Tasks in the whole set (before `limit`).
    pub of: usize,
    pub csr: MeanStd,
    pub cgc: MeanStd,
    pub exe: MeanStd,
    pub spl: MeanStd,
    pub latency_s: MeanStd,
    pub csr_by_phase: Vec<MeanStd>,
    pub streams: Vec<Stream>,
}

/// A whole run, as written to `eval/results/<suite>/<config>.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunResult {
    pub meta: Meta,
    pub suite: String,
    pub config: String,
    pub mode: Loop,
    pub options: EvalOptions,
    pub sets: Vec<SetResult>,
}

/// A parsed and grounded task, shared by every order.
struct Loaded {
    problem: Problem,
    task: GroundTask,
}

/// How a batch of runs shares the machine.
#[derive(Debug, Clone, Copy)]
pub struct Schedule {
    /// Streams run at once, each on its own thread with its own agent (on a GPU they share
    /// the process's CUDA context, and each thread launches on its own stream).
    pub parallel: usize,
    /// No stream starts once this much time has passed since the batch began; streams in
    /// flight finish, and each run is recorded with the streams that did.
    pub deadline: Option<Duration>,
    /// A stream still running this long after the batch began is abandoned (not recorded),
    /// so that the batch ends in time.
    pub cutoff: Option<Duration>,
}

impl Default for Schedule {
    fn default() -> Self {
        Schedule {
            parallel: 1,
            deadline: None,
            cutoff: None,
        }
    }
}

/// How one run of a batch ended.
#[derive(Debug)]
pub struct Finished {
    /// `suite/config`, as the results folder names it.
    pub name: String,
    /// The recorded run; `None` when the deadline left it no stream.
    pub result: Result<Option<RunResult>, EvalError>,
}

/// Runs the evaluation and writes its files; returns the result.
pub fn run(opts: &EvalOptions) -> Result<RunResult, EvalError> {
    run_parallel(opts, Schedule::default())
}

/// One run, its streams spread as `schedule` says.
pub fn run_parallel(opts: &EvalOptions, schedule: Schedule) -> Result<RunResult, EvalError> {
    let mut done = run_batch(std::slice::from_ref(opts), schedule)?;
    match done.pop().map(|f| f.result) {
        Some(Ok(Some(r))) => Ok(r),
        Some(Err(e)) => Err(e),
        _ => Err(EvalError::Agent(
            "the deadline passed before any stream ran".into(),
        )),
    }
}

/// One run, ready to stream: its suite, domain, parsed tasks and the orders of each set.
struct Prepared<'a> {
    opts: &'a EvalOptions,
    suite: &'static Suite,
    domain: Domain,
    optimal: &'a Optimal,
    cache: HashMap<String, Loaded>,
    sets: Vec<PreparedSet>,
    load_at_start: String,
}

struct PreparedSet {
    name: String,
    /// Tasks in the whole set (before `limit`).
    of: usize,
    /// The task list of each order (seed = index).
    orders: Vec<Vec<String>>,
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .trim()
        .to_string()
}

fn prepare<'a>(
    opts: &'a EvalOptions,
    optimal: &'a Optimal,
    split: &VhSplit,
) -> Result<Prepared<'a>, EvalError> {
    let suite = Suite::find(&opts.suite)?;
    if opts.drop > 0.0 && suite.mode == Loop::Closed {
        return Err(EvalError::Agent(
            "--drop applies to open-loop suites only".into(),
        ));
    }
    let split = match suite.mode {
        Loop::Closed => bundle_split(&opts.agent, suite, split)?,
        Loop::Open => split.clone(),
    };
    let split = &split;
    let dir = crate::assets::dir();
    let domain = Domain::from_file(&dir.join(suite.domain)).map_err(EvalError::pddl)?;
    let names: Vec<String> = if opts.sets.is_empty() {
        suite.sets.iter().map(|s| s.to_string()).collect()
    } else {
        opts.sets.clone()
    };
    let orders = opts.orders.unwrap_or(suite.orders);
    let mut cache: HashMap<String, Loaded> = HashMap::new();
    let mut sets = Vec::new();
    for name in names {
        let all = suite.tasks(&name, optimal, split)?;
        let per = opts.limit.map_or(all.len(), |l| l.min(all.len()));
        let mut lists = Vec::with_capacity(orders);
        for seed in 0..orders as u64 {
            let mut order = suite.order(&all, seed, split)?;
            order.truncate(per);
            for t in &order {
                if !cache.contains_key(t) {
                    let problem =
                        Problem::from_file(&dir.join(t), &domain).map_err(EvalError::pddl)?;
                    let task = GroundTask::new(&domain, &problem).map_err(EvalError::pddl)?;
                    cache.insert(t.clone(), Loaded { problem, task });
                }
            }
            lists.push(order);
        }
        sets.push(PreparedSet {
            name,
            of: all.len(),
            orders: lists,
        });
    }
    Ok(Prepared {
        opts,
        suite,
        domain,
        optimal,
        cache,
        sets,
        load_at_start: load_average(),
    })
}

/// The VirtualHome split a run uses: the lists of the bundle's training config (the run's
/// bundle, or for the planner the suite's default bundle) when that bundle exists, the
/// committed `eval/splits/virtualhome.json` otherwise (no bundle: only the planner runs).
fn bundle_split(agent: &AgentSpec, suite: &Suite, split: &VhSplit) -> Result<VhSplit, EvalError> {
    let dir = match agent {
        AgentSpec::Nesypr { bundle, .. } => bundle.clone(),
        _ => Path::new("models").join(suite.bundle),
    };
    if !dir.join(crate::bundle::MANIFEST).is_file() {
        return Ok(split.clone());
    }
    let bad = |e: &dyn std::fmt::Display| EvalError::Split(format!("{}: {e}", dir.display()));
    let m = crate::bundle::Manifest::read(&dir).map_err(|e| bad(&e))?;
    let config: crate::train::TrainConfig =
        toml::from_str(&m.training.config).map_err(|e| bad(&e))?;
    split.adopt(&config, &format!("{}'s training config", dir.display()))
}

/// One stream of a batch: run `run`, its set `set`, order `seed`.
#[derive(Debug, Clone, Copy)]
struct Unit {
    run: usize,
    set: usize,
    seed: usize,
}

/// What the workers share about one run.
#[derive(Default)]
struct Progress {
    /// `streams[set][seed]`, filled as they finish.
    streams: Vec<Vec<Option<Stream>>>,
    /// Units not yet finished or skipped.
    left: usize,
    error: Option<EvalError>,
    /// Seconds the finished streams took, summed.
    stream_s: f64,
}

/// Runs several evaluations as one pool of streams (every run's first order first, then
/// every run's second, …), `schedule.parallel` at a time, and writes each run's files as
/// soon as its last stream ends. A run that fails (its bundle is missing, say) is reported
/// and the others go on.
pub fn run_batch(runs: &[EvalOptions], schedule: Schedule) -> Result<Vec<Finished>, EvalError> {
    let start = Instant::now();
    let optimal = Optimal::read(Path::new(OPTIMAL_FILE))?;
    let needs_split = runs
        .iter()
        .any(|o| Suite::find(&o.suite).is_ok_and(|s| s.mode == Loop::Closed));
    let split = if needs_split {
        VhSplit::read(Path::new(SPLIT_FILE))?
    } else {
        VhSplit::default()
    };
    let prepared: Vec<Result<Prepared, EvalError>> =
        runs.iter().map(|o| prepare(o, &optimal, &split)).collect();
    let mut units = Vec::new();
    let deepest = prepared
        .iter()
        .flatten()
        .flat_map(|p| p.sets.iter().map(|s| s.orders.len()))
        .max()
        .unwrap_or(0);
    for seed in 0..deepest {
        for (run, p) in prepared.iter().enumerate() {
            let Ok(p) = p else { continue };
            for (set, s) in p.sets.iter().enumerate() {
                if seed < s.orders.len() {
                    units.push(Unit { run, set, seed });
                }
            }
        }
    }
    let progress: Vec<Mutex<Progress>> = prepared
        .iter()
        .map(|p| {
            let mut g = Progress::default();
            if let Ok(p) = p {
                g.streams = p.sets.iter().map(|s| vec![None; s.orders.len()]).collect();
                g.left = p.sets.iter().map(|s| s.orders.len()).sum();
            }
            Mutex::new(g)
        })
        .collect();
    let total: usize = units
        .iter()
        .filter_map(|u| {
            let p = prepared[u.run].as_ref().ok()?;
            Some(p.sets[u.set].orders[u.seed].len())
        })
        .sum();
    let what = match runs {
        [one] => one.suite.clone(),
        _ => format!("{} runs", runs.len()),
    };
    let bar = report::progress(total as u64, &what);
    let next = AtomicUsize::new(0);
    let writing = Mutex::new(());
    let slots: Vec<Mutex<Option<Finished>>> = (0..runs.len()).map(|_| Mutex::new(None)).collect();
    let worker = || {
        loop {
            let i = next.fetch_add(1, Ordering::Relaxed);
            let Some(&u) = units.get(i) else { break };
            let Ok(p) = &prepared[u.run] else { continue };
            let late = schedule.deadline.is_some_and(|d| start.elapsed() >= d);
            let failed = lock(&progress[u.run]).error.is_some();
            let outcome = if late || failed {
                None
            } else {
                let t0 = Instant::now();
                let cutoff = schedule.cutoff.map(|c| start + c);
                Some(stream_unit(p, u, &bar, cutoff).map(|s| (s, t0.elapsed().as_secs_f64())))
            };
            let mut g = lock(&progress[u.run]);
            match outcome {
                Some(Ok((s, secs))) => {
                    g.streams[u.set][u.seed] = Some(s);
                    g.stream_s += secs;
                }
                Some(Err(EvalError::Cutoff)) | None => {}
                Some(Err(e)) => {
                    // The run's first error is the one reported.
                    g.error.get_or_insert(e);
                }
            }
            g.left -= 1;
            if g.left == 0 {
                let g = std::mem::take(&mut *g);
                let _w = lock(&writing);
                let result = match g.error {
                    Some(e) => Err(e),
                    None => record(p, g.streams, g.stream_s, start, schedule),
                };
                *lock(&slots[u.run]) = Some(Finished {
                    name: format!("{}/{}", p.suite.name, label(p.opts)),
                    result,
                });
            }
        }
    };
    std::thread::scope(|sc| {
        for _ in 0..schedule.parallel.max(1).min(units.len().max(1)) {
            sc.spawn(worker);
        }
    });
    bar.finish_and_clear();
    let finished = prepared
        .into_iter()
        .zip(slots)
        .zip(runs)
        .filter_map(|((p, slot), o)| match p {
            Err(e) => Some(Finished {
                name: format!("{}/{}", o.suite, label(o)),
                result: Err(e),
            }),
            Ok(_) => slot.into_inner().unwrap_or_else(|e| e.into_inner()),
        })
        .collect();
    Ok(finished)
}

/// A lock that a panicked worker left poisoned still guards plain data.
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The name a run's files take.
fn label(opts: &EvalOptions) -> String {
    let continual = if opts.continual { "-continual" } else { "" };
    opts.agent.label() + &drop_suffix(opts.drop) + continual
}

/// One order of one set, from a fresh agent.
fn stream_unit(
    p: &Prepared,
    u: Unit,
    bar: &indicatif::ProgressBar,
    cutoff: Option<Instant>,
) -> Result<Stream, EvalError> {
    let mut agent = p.opts.agent.build(p.suite.mode)?;
    let mut ids = 0u64;
    let mut ctx = Ctx {
        agent: agent.as_mut(),
        domain: &p.domain,
        cache: &p.cache,
        optimal: p.optimal,
        opts: p.opts,
        mode: p.suite.mode,
        ids: &mut ids,
        seed: u.seed as u64,
        what: format!("{} {}", label(p.opts), p.sets[u.set].name),
        cutoff,
    };
    ctx.stream(&p.sets[u.set].orders[u.seed], bar)
}

/// Summarizes a run's finished streams and writes its files.
fn record(
    p: &Prepared,
    streams: Vec<Vec<Option<Stream>>>,
    stream_s: f64,
    start: Instant,
    schedule: Schedule,
) -> Result<Option<RunResult>, EvalError> {
    let mut out = Vec::new();
    for (set, streams) in p.sets.iter().zip(streams) {
        let streams: Vec<Stream> = streams.into_iter().flatten().collect();
        if streams.is_empty() {
            continue;
        }
        let per = set.orders.first().map_or(0, Vec::len);
        let mut r = summarize(&set.name, per, set.of, streams, p.opts.phases);
        // The file keeps the first order's per-task records; the other orders' metrics.
        for s in r.streams.iter_mut().skip(1) {
            s.records.clear();
        }
        out.push(r);
    }
    if out.is_empty() {
        return Ok(None);
    }
    let result = RunResult {
        meta: Meta {
            machine: crate::train::machine(),
            commit: report::commit(),
            date: report::utc_now(),
            command: p.opts.command.clone(),
            wall_s: start.elapsed().as_secs_f64(),
            load_at_start: p.load_at_start.clone(),
            parallel: schedule.parallel.max(1),
            stream_s,
        },
        suite: p.suite.name.into(),
        config: label(p.opts),
        mode: p.suite.mode,
        options: p.opts.clone(),
        sets: out,
    };
    report::write_run(&p.opts.out, &result)?;
    Ok(Some(result))
}

fn drop_suffix(drop: f64) -> String {
    if drop > 0.0 {
        format!("-drop{}", (drop * 100.0).round() as u32)
    } else {
        String::new()
    }
}

fn summarize(set: &str, tasks: usize, of: usize, streams: Vec<Stream>, phases: usize) -> SetResult {
    let col = |f: &dyn Fn(&Metrics) -> f64| {
        MeanStd::of(&streams.iter().map(|s| f(&s.metrics)).collect::<Vec<_>>())
    };
    let n_phases = metrics::phase_ends(tasks, phases).len();
    let csr_by_phase = (0..n_phases)
        .map(|k| {
            MeanStd::of(
                &streams
                    .iter()
                    .filter_map(|s| s.csr_by_phase.get(k).copied())
                    .collect::<Vec<_>>(),
            )
        })
        .collect();
    SetResult {
        set: set.into(),
        tasks,
        of,
        csr: col(&|m| m.csr),
        cgc: col(&|m| m.cgc),
        exe: col(&|m| m.exe),
        spl: col(&|m| m.spl),
        latency_s: col(&|m| m.latency_s),
        csr_by_phase,
        streams,
    }
}

/// What one stream needs.
struct Ctx<'a> {
    agent: &'a mut dyn Agent,
    domain: &'a Domain,
    cache: &'a HashMap<String, Loaded>,
    optimal: &'a Optimal,
    opts: &'a EvalOptions,
    mode: Loop,
    ids: &'a mut u64,
    seed: u64,
    /// The progress bar's name for this stream.
    what: String,
    /// When the stream is abandoned (`EvalError::Cutoff`).
    cutoff: Option<Instant>,
}

impl Ctx<'_> {
    /// One task; `feedback` off while re-evaluating.
    fn task(&mut self, name: &str, index: usize, feedback: bool) -> Result<TaskRecord, EvalError> {
        if self.cutoff.is_some_and(|c| Instant::now() >= c) {
            return Err(EvalError::Cutoff);
        }
        let l = &self.cache[name];
        *self.ids += 1;
        let ep = Episode {
            id: *self.ids,
            name,
            domain: self.domain,
            problem: &l.problem,
            task: &l.task,
            optimal: self.optimal.length(name)?,
            feedback,
        };
        match self.mode {
            Loop::Closed => closed_loop(self.agent, &ep, self.opts.step_budget),
            Loop::Open if self.opts.drop > 0.0 => {
                // The same facts go missing for a task in every pass of one order.
                let seed = self.seed.wrapping_mul(1_000_003).wrapping_add(index as u64);
                let (obs, k) = drop_facts(self.domain, &l.problem, self.opts.drop, seed);
                open_loop(self.agent, &ep, &obs, k)
            }
            Loop::Open => open_loop(self.agent, &ep, &l.problem, 0),
        }
    }

    /// Runs `order` as one continual stream from a reset agent; with `continual`, first a
    /// zero-shot pass (no feedback), then after each phase a re-evaluation of the tasks met
    /// so far (no feedback).
    fn stream(
        &mut self,
        order: &[String],
        bar: &indicatif::ProgressBar,
    ) -> Result<Stream, EvalError> {
        let ends = metrics::phase_ends(order.len(), self.opts.phases);
        let mut zero = Vec::new();
        let mut reeval = Vec::new();
        if self.opts.continual {
            self.agent.reset()?;
            for (i, t) in order.iter().enumerate() {
                zero.push(self.task(t, i, false)?.score.success);
            }
        }
        self.agent.reset()?;
        let mut records = Vec::with_capacity(order.len());
        let mut from = 0;
        let mut solved = 0;
        for &end in &ends {
            for (i, t) in order.iter().enumerate().take(end).skip(from) {
                let r = self.task(t, i, true)?;
                solved += r.score.success as usize;
                let csr = 100.0 * solved as f64 / (records.len() + 1) as f64;
                bar.set_message(format!("{} order {} CSR {csr:.1}%", self.what, self.seed));
                records.push(r);
                bar.inc(1);
            }
            from = end;
            if self.opts.continual {
                let mut r = Vec::with_capacity(end);
                for (i, t) in order.iter().enumerate().take(end) {
                    r.push(self.task(t, i, false)?.score.success);
                }
                reeval.push(r);
            }
        }
        let continual = if self.opts.continual {
            let online: Vec<bool> = records.iter().map(|r| r.score.success).collect();
            Some(metrics::continual(&zero, &online, &ends, &reeval)?)
        } else {
            None
        };
        Ok(Stream {
            seed: self.seed,
            metrics: Metrics::of(&records),
            csr_by_phase: metrics::csr_by_phase(&records, self.opts.phases),
            continual,
            records,
        })
    }
}

/// How `nesypr eval` names an agent.
#[derive(Debug, Clone)]
pub struct AgentArgs {
    /// `--config`: an ablation name, `without-book`, `base`, `memoryless`, `planner` or
    /// `planner-optimal`.
    pub config: String,
    pub constrain: String,
    /// The bundle folder (`None`: `models/<suite's bundle>`).
    pub bundle: Option<PathBuf>,
    pub timeout_s: Option<f64>,
    pub threads: usize,
    pub max_plan_tokens: usize,
    pub max_task_tokens: usize,
    /// `cpu` or `cuda[:N]`.
    pub device: String,
    pub dtype: String,
    /// Draft tokens per decoding pass (none: the device's default).
    pub max_draft: Option<usize>,
}

impl AgentSpec {
    /// The agent `args` name for `suite`.
    pub fn parse(args: &AgentArgs, suite: &str) -> Result<AgentSpec, EvalError> {
        let name = args.config.as_str();
        if name == "fast-downward" {
            return Ok(AgentSpec::FastDownward {
                timeout_s: args.timeout_s,
            });
        }
        if name == "planner" || name == "planner-optimal" {
            return Ok(AgentSpec::Planner {
                optimal: name == "planner-optimal",
                timeout_s: args.timeout_s,
            });
        }
        let (ablation, without_book, without_memory) = match name {
            "without-book" | "memoryless" => ("without-cp", name == "without-book", false),
            "base" => ("without-cp", false, true),
            a if Ablation::NAMES.contains(&a) => (a, false, false),
            _ => {
                return Err(EvalError::Unknown {
                    what: "configuration",
                    name: name.into(),
                    known: format!(
                        "{}, without-book, base, memoryless, planner, planner-optimal, \
                         fast-downward",
                        Ablation::NAMES.join(", ")
                    ),
                });
            }
        };
        // The memory-less baseline's bundle is the suite's, trained as an adapter.
        let memoryless = name == "memoryless";
        let bundle = match &args.bundle {
            Some(b) => b.clone(),
            None => {
                let b = Suite::find(suite)?.bundle;
                Path::new("models").join(if memoryless {
                    format!("{b}-adapter")
                } else {
                    b.to_string()
                })
            }
        };
        Ok(AgentSpec::Nesypr {
            bundle,
            ablation: ablation.into(),
            constrain: args.constrain.clone(),
            without_book,
            without_memory,
            memoryless,
            threads: args.threads,
            max_plan_tokens: args.max_plan_tokens,
            max_task_tokens: args.max_task_tokens,
            device: args.device.clone(),
            dtype: args.dtype.clone(),
            max_draft: args.max_draft,
        })
    }
}

/// Recomputes the committed caches: every problem's optimal length (`eval/optimal.json`,
/// when `lengths`; otherwise the committed one is read) and, from it, the VirtualHome
/// split (`eval/splits/virtualhome.json`).
pub fn refresh_cache(lengths: bool) -> Result<(), EvalError> {
    let vh = virtualhome_problems()?;
    let opt = if lengths {
        let mut opt = Optimal::default();
        for name in SUITES_PDDLGYM {
            let (train, test) = super::suite::pddlgym_folders(name);
            for folder in [train, test] {
                let tasks = super::suite::asset_paths(&folder)?;
                let bar = report::progress(tasks.len() as u64, &folder);
                opt.compute(&format!("pddlgym/{name}.pddl"), &tasks, &mut |_, _| {
                    bar.inc(1)
                })?;
                bar.finish_and_clear();
            }
        }
        let bar = report::progress(vh.len() as u64, "virtualhome");
        opt.compute(super::suite::VH_DOMAIN, &vh, &mut |_, _| bar.inc(1))?;
        bar.finish_and_clear();
        opt.write(Path::new(OPTIMAL_FILE))?;
        opt
    } else {
        Optimal::read(Path::new(OPTIMAL_FILE))?
    };
    let problems: Vec<(String, Option<usize>)> = vh
        .iter()
        .map(|t| Ok((t.clone(), opt.length(t)?)))
        .collect::<Result<_, EvalError>>()?;
    report::write_json(Path::new(SPLIT_FILE), &VhSplit::derive(&problems))
}

/// Every VirtualHome problem, by task type then name.
pub fn virtualhome_problems() -> Result<Vec<String>, EvalError> {
    let root = crate::assets::dir().join(super::suite::VH_PROBLEMS);
    let rd = std::fs::read_dir(&root).map_err(|source| EvalError::Io {
        path: root.clone(),
        source,
    })?;
    let mut types: Vec<String> = rd
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    types.sort();
    let mut vh = Vec::new();
    for t in &types {
        vh.extend(super::suite::asset_paths(&format!(
            "{}/{t}",
            super::suite::VH_PROBLEMS
        ))?);
    }
    Ok(vh)
}

const SUITES_PDDLGYM: [&str; 3] = ["minecraft", "rearrangement", "glibrearrangement"];

#[cfg(test)]
mod tests {
    use super::*;

    fn args(config: &str) -> AgentArgs {
        AgentArgs {
            config: config.into(),
            constrain: "none".into(),
            bundle: None,
            timeout_s: None,
            threads: 1,
            max_plan_tokens: 16,
            max_task_tokens: 1024,
            device: "cpu".into(),
            dtype: "f16".into(),
            max_draft: None,
        }
    }

    #[test]
    fn memoryless_is_the_suites_adapter_bundle_and_nothing_else() {
        let spec = AgentSpec::parse(&args("memoryless"), "minecraft").unwrap();
        assert_eq!(spec.label(), "memoryless");
        let AgentSpec::Nesypr {
            bundle, ablation, ..
        } = &spec
        else {
            panic!("{spec:?}")
        };
        assert_eq!(bundle, Path::new("models/minecraft-adapter"));
        assert_eq!(ablation, "without-cp");
        // `memoryless` on another bundle: refused before the model loads.
        let refusal = |bundle: &str| {
            let spec = AgentSpec::parse(
                &AgentArgs {
                    bundle: Some(bundle.into()),
                    ..args("memoryless")
                },
                "minecraft",
            )
            .unwrap();
            spec.build(Loop::Open).err().unwrap().to_string()
        };
        // A memory bundle is not the baseline's.
        let e = refusal("models/minecraft");
        assert!(e.contains("needs an adapter bundle"), "{e}");
        // A bundle not trained yet says how to train it.
        let e = refusal("models/no-such-adapter");
        assert!(
            e.contains("nesypr train --config models/no-such-adapter.toml"),
            "{e}"
        );
        let full = AgentSpec::parse(&args("full"), "minecraft").unwrap();
        assert_eq!(full.label(), "full");
    }
}
