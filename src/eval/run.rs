//! One evaluation run: a suite's task sets, each in several seeded orders (one continual
//! stream per order, the agent reset in between), optionally the 15-phase re-evaluation
//! of Table 4, recorded as JSON + Markdown + SVG under `eval/results/<suite>/`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::agent::{Agent, PlannerAgent, RuntimeAgent};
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
    /// the memory module (the base LM).
    Nesypr {
        bundle: PathBuf,
        ablation: String,
        constrain: String,
        without_book: bool,
        without_memory: bool,
        threads: usize,
        max_plan_tokens: usize,
    },
    /// The symbolic planner: satisficing (lazy GBFS, h_FF) or optimal (A*, LM-cut),
    /// within `timeout_s` per plan.
    Planner {
        optimal: bool,
        timeout_s: Option<f64>,
    },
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
                ..
            } => {
                let mut s = if *without_memory {
                    "base".to_string()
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
                threads,
                max_plan_tokens,
            } => {
                let bad = |e: &dyn std::fmt::Display| EvalError::Agent(e.to_string());
                let opts = RuntimeOptions {
                    ablation: ablation.parse::<Ablation>().map_err(|e| bad(&e))?,
                    constrain: constrain.parse::<Mode>().map_err(|e| bad(&e))?,
                    without_book: *without_book,
                    without_memory: *without_memory,
                    threads: *threads,
                    max_plan_tokens: *max_plan_tokens,
                    // The closed loop executes one action per observation.
                    max_actions: (mode == Loop::Closed).then_some(1),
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
                let timeout = timeout_s
                    .map(Duration::try_from_secs_f64)
                    .transpose()
                    .map_err(|e| EvalError::Agent(format!("planner timeout: {e}")))?;
                Ok(Box::new(PlannerAgent::new(cfg, timeout)))
            }
        }
    }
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

/// Runs the evaluation and writes its files; returns the result.
pub fn run(opts: &EvalOptions) -> Result<RunResult, EvalError> {
    let start = Instant::now();
    let load_at_start = std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .trim()
        .to_string();
    let suite = Suite::find(&opts.suite)?;
    if opts.drop > 0.0 && suite.mode == Loop::Closed {
        return Err(EvalError::Agent(
            "--drop applies to open-loop suites only".into(),
        ));
    }
    let optimal = Optimal::read(Path::new(OPTIMAL_FILE))?;
    let split = match suite.mode {
        Loop::Closed => VhSplit::read(Path::new(SPLIT_FILE))?,
        Loop::Open => VhSplit::default(),
    };
    let dir = crate::assets::dir();
    let domain = Domain::from_file(&dir.join(suite.domain)).map_err(EvalError::pddl)?;
    let mut agent = opts.agent.build(suite.mode)?;
    let sets: Vec<String> = if opts.sets.is_empty() {
        suite.sets.iter().map(|s| s.to_string()).collect()
    } else {
        opts.sets.clone()
    };
    let orders = opts.orders.unwrap_or(suite.orders);
    let mut cache: HashMap<String, Loaded> = HashMap::new();
    let mut ids = 0u64;
    let mut out = Vec::new();
    for set in &sets {
        let all = suite.tasks(set, &optimal, &split)?;
        let per = opts.limit.map_or(all.len(), |l| l.min(all.len()));
        let bar = report::progress((orders * per) as u64, &format!("{} {set}", suite.name));
        let mut streams = Vec::new();
        for seed in 0..orders as u64 {
            let mut order = suite.order(&all, seed, &split)?;
            order.truncate(per);
            for t in &order {
                if !cache.contains_key(t) {
                    let problem =
                        Problem::from_file(&dir.join(t), &domain).map_err(EvalError::pddl)?;
                    let task = GroundTask::new(&domain, &problem).map_err(EvalError::pddl)?;
                    cache.insert(t.clone(), Loaded { problem, task });
                }
            }
            let mut ctx = Ctx {
                agent: agent.as_mut(),
                domain: &domain,
                cache: &cache,
                optimal: &optimal,
                opts,
                mode: suite.mode,
                ids: &mut ids,
                seed,
            };
            let stream = ctx.stream(&order, &bar)?;
            streams.push(stream);
        }
        bar.finish_and_clear();
        let mut r = summarize(set, per, all.len(), streams, opts.phases);
        // The file keeps order 0's per-task records; the other orders' metrics.
        for s in r.streams.iter_mut().skip(1) {
            s.records.clear();
        }
        out.push(r);
    }
    let config = opts.agent.label() + &drop_suffix(opts.drop);
    let result = RunResult {
        meta: Meta {
            machine: crate::train::machine(),
            commit: report::commit(),
            date: report::utc_now(),
            command: opts.command.clone(),
            wall_s: start.elapsed().as_secs_f64(),
            load_at_start,
        },
        suite: suite.name.into(),
        config,
        mode: suite.mode,
        options: opts.clone(),
        sets: out,
    };
    report::write_run(&opts.out, &result)?;
    Ok(result)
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
}

impl Ctx<'_> {
    /// One task; `feedback` off while re-evaluating.
    fn task(&mut self, name: &str, index: usize, feedback: bool) -> Result<TaskRecord, EvalError> {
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
                bar.set_message(format!("order {} CSR {csr:.1}%", self.seed));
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
    /// `--config`: an ablation name, `without-book`, `base`, `planner` or
    /// `planner-optimal`.
    pub config: String,
    pub constrain: String,
    /// The bundle folder (`None`: `models/<suite's bundle>`).
    pub bundle: Option<PathBuf>,
    pub timeout_s: Option<f64>,
    pub threads: usize,
    pub max_plan_tokens: usize,
}

impl AgentSpec {
    /// The agent `args` name for `suite`.
    pub fn parse(args: &AgentArgs, suite: &str) -> Result<AgentSpec, EvalError> {
        let name = args.config.as_str();
        if name == "planner" || name == "planner-optimal" {
            return Ok(AgentSpec::Planner {
                optimal: name == "planner-optimal",
                timeout_s: args.timeout_s,
            });
        }
        let (ablation, without_book, without_memory) = match name {
            "without-book" => ("without-cp", true, false),
            "base" => ("without-cp", false, true),
            a if Ablation::NAMES.contains(&a) => (a, false, false),
            _ => {
                return Err(EvalError::Unknown {
                    what: "configuration",
                    name: name.into(),
                    known: format!(
                        "{}, without-book, base, planner, planner-optimal",
                        Ablation::NAMES.join(", ")
                    ),
                });
            }
        };
        let bundle = match &args.bundle {
            Some(b) => b.clone(),
            None => Path::new("models").join(Suite::find(suite)?.bundle),
        };
        Ok(AgentSpec::Nesypr {
            bundle,
            ablation: ablation.into(),
            constrain: args.constrain.clone(),
            without_book,
            without_memory,
            threads: args.threads,
            max_plan_tokens: args.max_plan_tokens,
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
