//! Per-plan benchmark (issue 9): on each suite's test problems, the latency of one plan
//! split into prefill (the task prompt after the cached domain prefix, and the memory
//! write), bank reconstruction (R+ and R-) and decode; in and out tokens; peak resident
//! memory and, on a GPU, peak device memory; task success. Runs on the CPU backbone
//! (`--device cpu`, our kernels) or the candle forward on a GPU (`--device cuda`); with
//! `--check` it also runs the CPU path on every problem and compares the first plan
//! logits and the plans. Writes one JSON file (machine, commit, date, settings, rows).
//!
//! `--render A.json B.json …` writes bench/results/plan.md and plan.svg from recorded
//! runs, beside the paper's device table and Fast Downward's recorded wall times
//! (bench/results/planner.json).
//!
//! Usage: cargo bench --bench plan -- [--device cpu|cuda|candle-cpu] [--dtype f16|bf16|f32]
//!   [--rule greedy|contrastive|both] [--every K] [--limit N] [--suites a,b] [--threads N]
//!   [--check] [--bundle DIR] [--out FILE]

mod render;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::DType;
use nesypr::bank::{Banks, DEFAULT_THRESHOLD, Gram, Polarity, Reconstruction, Shape};
use nesypr::bundle::Bundle;
use nesypr::decode::{Decoder, DeviceBranches, Rule, THETA};
use nesypr::memory::{MemoryHook, MemoryWeights};
use nesypr::model::device::{self, Backend, DeviceModel, DevicePrefix, DeviceState};
use nesypr::model::generate::{Stop, prefill};
use nesypr::model::gguf::GgufFile;
use nesypr::model::kv_cache::{KvCache, Prefix};
use nesypr::model::llama::{Model, Row, Scratch};
use nesypr::model::tokenizer::Tokenizer;
use nesypr::pddl::{Domain, GroundTask, Problem};
use nesypr::prompt::{self, View};
use nesypr::train::score::judge;
use serde::Serialize;

/// The suites: name, domain file and test folder under the assets.
const SUITES: [(&str, &str, &str); 4] = [
    (
        "minecraft",
        "pddlgym/minecraft.pddl",
        "pddlgym/minecraft_test",
    ),
    (
        "rearrangement",
        "pddlgym/rearrangement.pddl",
        "pddlgym/rearrangement_test",
    ),
    (
        "glibrearrangement",
        "pddlgym/glibrearrangement.pddl",
        "pddlgym/glibrearrangement_test",
    ),
    (
        "virtualhome",
        "virtualhome/virtualhome.pddl",
        "virtualhome/problem_pddl",
    ),
];
const MAX_TOKENS: usize = 96;
const MAX_PROMPT: usize = 2048;

#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct PlanRow {
    pub suite: String,
    pub problem: String,
    pub rule: String,
    pub prefill_s: f64,
    pub reconstruct_s: f64,
    pub decode_s: f64,
    pub total_s: f64,
    pub in_tokens: usize,
    pub out_tokens: usize,
    pub forwards: usize,
    pub success: bool,
    /// With --check: the CPU path's plan is the same token for token.
    pub same_plan_as_cpu: Option<bool>,
    /// With --check: max |Δ| and ‖Δ‖/‖cpu‖ of the first plan logits against the CPU's.
    pub logits_max_abs: Option<f32>,
    pub logits_rel_norm: Option<f32>,
    pub logits_range: Option<f32>,
    pub same_first_token: Option<bool>,
}

#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct Run {
    pub machine: String,
    pub device: String,
    pub commit: String,
    pub date: String,
    pub load_average_at_start: String,
    pub settings: String,
    pub bundle: String,
    pub peak_rss_mb: f64,
    /// Device memory in use (every process) once the CUDA context is up, before loading.
    pub device_baseline_mb: Option<f64>,
    /// Peak device memory in use (every process) after a plan.
    pub device_memory_mb: Option<f64>,
    pub load_s: f64,
    pub rows: Vec<PlanRow>,
}

struct Args {
    backend: Backend,
    /// `--device candle-cpu`: the device path on candle's CPU device (slow), to check the
    /// GPU code without a GPU.
    candle_cpu: bool,
    dtype: DType,
    rules: Vec<Rule>,
    every: usize,
    limit: Option<usize>,
    suites: Vec<String>,
    threads: usize,
    check: bool,
    out: Option<PathBuf>,
    bundle: PathBuf,
}

fn parse() -> Result<Option<Args>> {
    let mut a = Args {
        backend: Backend::Cpu,
        candle_cpu: false,
        dtype: DType::F16,
        rules: vec![Rule::Greedy, Rule::Contrastive { theta: THETA }],
        every: 9,
        limit: None,
        suites: SUITES.iter().map(|s| s.0.to_string()).collect(),
        threads: 2,
        check: false,
        out: None,
        bundle: Path::new(env!("CARGO_MANIFEST_DIR")).join("models/minecraft"),
    };
    let mut it = std::env::args().skip(1);
    let mut render: Vec<PathBuf> = Vec::new();
    while let Some(flag) = it.next() {
        let mut value = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--device" => match value()?.as_str() {
                "candle-cpu" => a.candle_cpu = true,
                d => a.backend = d.parse()?,
            },
            "--dtype" => {
                a.dtype = match value()?.as_str() {
                    "f16" => DType::F16,
                    "bf16" => DType::BF16,
                    "f32" => DType::F32,
                    d => bail!("--dtype {d}: f16, bf16 or f32"),
                }
            }
            "--rule" => {
                a.rules = match value()?.as_str() {
                    "greedy" => vec![Rule::Greedy],
                    "contrastive" => vec![Rule::Contrastive { theta: THETA }],
                    "both" => a.rules.clone(),
                    r => bail!("--rule {r}: greedy, contrastive or both"),
                }
            }
            "--every" => a.every = value()?.parse()?,
            "--limit" => a.limit = Some(value()?.parse()?),
            "--suites" => a.suites = value()?.split(',').map(str::to_string).collect(),
            "--threads" => a.threads = value()?.parse()?,
            "--check" => a.check = true,
            "--out" => a.out = Some(value()?.into()),
            "--bundle" => a.bundle = value()?.into(),
            "--render" => render.extend(it.by_ref().map(PathBuf::from)),
            "--bench" => {}
            _ => bail!("unknown flag {flag} (see the doc comment of bench/plan/main.rs)"),
        }
    }
    if !render.is_empty() {
        render::render(&render)?;
        return Ok(None);
    }
    Ok(Some(a))
}

/// The CPU path: the backbone, the memory hook, caches sharing the domain prefix.
struct Cpu<'w> {
    model: Model,
    scratch: Scratch,
    hook: MemoryHook<'w>,
}

impl Cpu<'_> {
    /// Greedy plan (the `without-cp` rule: banks unused).
    fn plan(&mut self, prefix: &Arc<Prefix>, task: &[u32], stop: &Stop) -> Result<Timed> {
        let (from, n) = (prefix.len(), task.len());
        let t0 = Instant::now();
        let mut cache =
            KvCache::with_prefix(self.model.config(), prefix.clone(), n + MAX_TOKENS + 1);
        self.hook.begin(0, from, from + n - 1)?;
        prefill(
            &self.model,
            &mut self.scratch,
            &mut cache,
            &task[..n - 1],
            &mut self.hook,
        )?;
        let t1 = Instant::now();
        let row = [Row {
            seq: 0,
            token: task[n - 1],
        }];
        self.model.forward(
            &mut self.scratch,
            &row,
            &mut [&mut cache],
            &mut self.hook,
            true,
        )?;
        let first = self.scratch.logits().to_vec();
        let mut dec = Decoder::new(Rule::Greedy, self.model.config().vocab, MAX_TOKENS);
        let d = dec.run(
            &self.model,
            &mut self.scratch,
            &mut [&mut cache],
            &mut self.hook,
            None,
            stop,
        )?;
        self.hook.check()?;
        let t2 = Instant::now();
        Ok(Timed {
            tokens: d.tokens,
            forwards: d.forwards + 1,
            prefill_s: (t1 - t0).as_secs_f64(),
            reconstruct_s: 0.0,
            decode_s: (t2 - t1).as_secs_f64(),
            first,
        })
    }
}

/// The device path: a state and a domain prefix per batch size (1 greedy, 2 contrastive).
struct Gpu {
    model: DeviceModel,
    states: [DeviceState; 2],
    prefixes: [Option<Arc<DevicePrefix>>; 2],
    banks: Banks,
    recon: Reconstruction,
    peak: usize,
}

struct Timed {
    tokens: Vec<u32>,
    forwards: usize,
    prefill_s: f64,
    reconstruct_s: f64,
    decode_s: f64,
    first: Vec<f32>,
}

impl Gpu {
    fn set_prefix(&mut self, tokens: &[u32]) -> Result<()> {
        for b in 0..2 {
            self.prefixes[b] = Some(self.model.prefix(tokens, b + 1)?);
        }
        Ok(())
    }

    fn plan(&mut self, rule: Rule, task: &[u32], stop: &Stop) -> Result<Timed> {
        let b = rule.branches();
        let st = &mut self.states[b - 1];
        let t0 = Instant::now();
        st.reset(self.prefixes[b - 1].as_ref())?;
        st.prompt(&self.model, task)?;
        let t1 = Instant::now();
        if b == 2 {
            let codes = st.procedure().context("the bundle has memory")?;
            self.banks.reconstruct(codes, &mut self.recon)?;
            st.set_procedure(&self.model, 0, self.recon.procedure(Polarity::Plus))?;
            st.set_procedure(&self.model, 1, self.recon.procedure(Polarity::Minus))?;
        }
        let t2 = Instant::now();
        st.start(&self.model, task[task.len() - 1])?;
        let first = st.logits()[..self.model.config().vocab].to_vec();
        let mut dec = Decoder::new(rule, self.model.config().vocab, MAX_TOKENS);
        let d = dec.run_on(
            &mut DeviceBranches {
                model: &self.model,
                state: st,
            },
            None,
            stop,
        )?;
        let t3 = Instant::now();
        if let Some(m) = device::memory_in_use(self.model.device()) {
            self.peak = self.peak.max(m);
        }
        Ok(Timed {
            tokens: d.tokens,
            forwards: d.forwards + 1,
            prefill_s: (t1 - t0).as_secs_f64(),
            reconstruct_s: (t2 - t1).as_secs_f64(),
            decode_s: (t3 - t2).as_secs_f64(),
            first,
        })
    }
}

fn rule_name(r: Rule) -> &'static str {
    match r {
        Rule::Greedy => "greedy",
        Rule::Contrastive { .. } => "contrastive",
    }
}

/// The problem files of a suite's test set, sorted by path (bench/planner's order), every
/// `every`-th, so that Fast Downward's recorded runs cover the same problems.
fn problems(folder: &str, every: usize) -> Result<Vec<PathBuf>> {
    let dir = nesypr::assets::dir().join(folder);
    let mut files = Vec::new();
    let mut walk = vec![dir.clone()];
    while let Some(d) = walk.pop() {
        for e in
            std::fs::read_dir(&d).with_context(|| format!("{} (run tools/setup)", d.display()))?
        {
            let p = e?.path();
            if p.is_dir() {
                walk.push(p);
            } else if p.extension().is_some_and(|x| x == "pddl") {
                files.push(p);
            }
        }
    }
    files.sort();
    Ok(files.into_iter().step_by(every.max(1)).collect())
}

fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

fn commit() -> String {
    std::env::var("NESYPR_COMMIT").unwrap_or_else(|_| {
        std::process::Command::new("git")
            .args(["rev-parse", "HEAD"])
            .output()
            .ok()
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
            .filter(|s| !s.is_empty())
            .unwrap_or_else(|| "unknown".into())
    })
}

fn compare(cpu: &[f32], dev: &[f32]) -> (f32, f32, f32, bool) {
    let (mut max, mut dn, mut cn) = (0f32, 0f64, 0f64);
    for (&c, &d) in cpu.iter().zip(dev) {
        max = max.max((c - d).abs());
        dn += ((c - d) as f64).powi(2);
        cn += (c as f64).powi(2);
    }
    let lo = cpu.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = cpu.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let am = |x: &[f32]| nesypr::model::generate::argmax(x);
    (max, (dn / cn).sqrt() as f32, hi - lo, am(cpu) == am(dev))
}

fn main() -> Result<()> {
    let Some(a) = parse()? else { return Ok(()) };
    let load0 = Instant::now();
    let (bundle, gguf_path) = Bundle::open(&a.bundle, None)?;
    let g = GgufFile::open(&gguf_path)?;
    let tok = Tokenizer::from_gguf(&g)?;
    let w: &MemoryWeights = &bundle.weights;
    let need_cpu = (a.backend == Backend::Cpu && !a.candle_cpu) || a.check;
    let mut cpu = if need_cpu {
        let model = Model::load(&g, a.threads)?;
        let scratch = model.scratch(64, 2);
        Some(Cpu {
            model,
            scratch,
            hook: MemoryHook::new(w, 2, MAX_PROMPT),
        })
    } else {
        None
    };
    let mc = w.config();
    let shape = Shape {
        units: mc.units,
        unit_dim: mc.unit_dim,
        chunks: mc.chunks(),
        slots: mc.slots,
        layers: mc.layers.len(),
        capacity_plus: 256,
        capacity_minus: 256,
    };
    let mut baseline = None;
    let mut gpu = match a.backend {
        Backend::Cpu if !a.candle_cpu => None,
        b => {
            let dev = if a.candle_cpu {
                candle_core::Device::Cpu
            } else {
                b.device()?
            };
            baseline = device::memory_in_use(&dev);
            let model = DeviceModel::load(&g, Some(w), &dev, a.dtype, 4096)?;
            let cap = 4096;
            let states = [
                model.state(1, cap, MAX_PROMPT)?,
                model.state(2, cap, MAX_PROMPT)?,
            ];
            let gram = Gram::from_book(w.book(), mc.units, mc.unit_dim)?;
            Some(Gpu {
                banks: Banks::in_memory(shape, gram, DEFAULT_THRESHOLD)?,
                recon: Reconstruction::new(&shape),
                model,
                states,
                prefixes: [None, None],
                peak: 0,
            })
        }
    };
    let load_s = load0.elapsed().as_secs_f64();
    if gpu.is_none() && a.rules.iter().any(|r| r.branches() == 2) {
        eprintln!(
            "note: contrastive planning on the CPU path waits for the runtime (issue 7); greedy only"
        );
    }
    let stop = Stop {
        max_tokens: MAX_TOKENS,
        tokens: tok.control_tokens().to_vec(),
    };
    let load_avg = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let mut rows = Vec::new();
    for (suite, domain_file, folder) in SUITES {
        if !a.suites.iter().any(|s| s == suite) {
            continue;
        }
        let domain = Domain::from_file(&nesypr::assets::dir().join(domain_file))?;
        let prefix_tokens = tok.encode(&prompt::domain_part(&domain))?;
        let cpu_prefix = match &mut cpu {
            Some(c) => {
                let mut cache = KvCache::new(c.model.config(), prefix_tokens.len());
                prefill(
                    &c.model,
                    &mut c.scratch,
                    &mut cache,
                    &prefix_tokens,
                    &mut (),
                )?;
                Some(cache.freeze())
            }
            None => None,
        };
        if let Some(gp) = &mut gpu {
            gp.set_prefix(&prefix_tokens)?;
        }
        let mut files = problems(folder, a.every)?;
        if let Some(l) = a.limit {
            files.truncate(l);
        }
        for file in files {
            let root = nesypr::assets::dir();
            let name = file
                .strip_prefix(&root)
                .unwrap_or(&file)
                .display()
                .to_string();
            let p = Problem::from_file(&file, &domain)?;
            let task = GroundTask::new(&domain, &p)?;
            let task_tokens = tok.encode(&prompt::task_part(&domain, &p, &View::default()))?;
            for &rule in &a.rules {
                let cpu_run = match (&mut cpu, &cpu_prefix) {
                    (Some(c), Some(pre)) if rule == Rule::Greedy => {
                        Some(c.plan(pre, &task_tokens, &stop)?)
                    }
                    _ => None,
                };
                let row = match &mut gpu {
                    Some(gp) => {
                        let t = gp.plan(rule, &task_tokens, &stop)?;
                        let text = tok.decode(&t.tokens)?;
                        let (success, ..) = judge(&task, &text);
                        let cmp = cpu_run.as_ref().map(|c| compare(&c.first, &t.first));
                        PlanRow {
                            suite: suite.into(),
                            problem: name.clone(),
                            rule: rule_name(rule).into(),
                            prefill_s: t.prefill_s,
                            reconstruct_s: t.reconstruct_s,
                            decode_s: t.decode_s,
                            total_s: t.prefill_s + t.reconstruct_s + t.decode_s,
                            in_tokens: task_tokens.len(),
                            out_tokens: t.tokens.len(),
                            forwards: t.forwards,
                            success,
                            same_plan_as_cpu: cpu_run.as_ref().map(|c| c.tokens == t.tokens),
                            logits_max_abs: cmp.map(|c| c.0),
                            logits_rel_norm: cmp.map(|c| c.1),
                            logits_range: cmp.map(|c| c.2),
                            same_first_token: cmp.map(|c| c.3),
                        }
                    }
                    None => {
                        let Some(c) = cpu_run else {
                            continue;
                        };
                        let text = tok.decode(&c.tokens)?;
                        let (success, ..) = judge(&task, &text);
                        PlanRow {
                            suite: suite.into(),
                            problem: name.clone(),
                            rule: rule_name(rule).into(),
                            prefill_s: c.prefill_s,
                            reconstruct_s: 0.0,
                            decode_s: c.decode_s,
                            total_s: c.prefill_s + c.decode_s,
                            in_tokens: task_tokens.len(),
                            out_tokens: c.tokens.len(),
                            forwards: c.forwards,
                            success,
                            same_plan_as_cpu: None,
                            logits_max_abs: None,
                            logits_rel_norm: None,
                            logits_range: None,
                            same_first_token: None,
                        }
                    }
                };
                eprintln!(
                    "{:<46} {:<11} {:>7.1} ms (prefill {:.1}, banks {:.2}, decode {:.1}) {} in / {} out{}{}",
                    row.problem,
                    row.rule,
                    row.total_s * 1e3,
                    row.prefill_s * 1e3,
                    row.reconstruct_s * 1e3,
                    row.decode_s * 1e3,
                    row.in_tokens,
                    row.out_tokens,
                    if row.success { " solved" } else { "" },
                    row.same_plan_as_cpu.map_or(String::new(), |s| format!(
                        " same-as-cpu={s} Δmax={:.3}",
                        row.logits_max_abs.unwrap_or(0.0)
                    )),
                );
                rows.push(row);
            }
        }
    }
    let run = Run {
        machine: nesypr::train::machine(),
        device: match a.backend {
            _ if a.candle_cpu => format!("candle-cpu, {:?}", a.dtype),
            Backend::Cpu => format!("cpu, {} threads", a.threads),
            Backend::Cuda(n) => format!("cuda:{n}, {:?}", a.dtype),
        },
        commit: commit(),
        date: render::now_utc(),
        load_average_at_start: load_avg.trim().to_string(),
        settings: format!(
            "every {}th test problem (sorted by path){}, mode none, max {MAX_TOKENS} tokens, rules {:?}, empty banks (capacity 256, υ {DEFAULT_THRESHOLD})",
            a.every,
            a.limit
                .map_or(String::new(), |l| format!(", at most {l} per suite")),
            a.rules.iter().map(|&r| rule_name(r)).collect::<Vec<_>>(),
        ),
        bundle: format!("models/minecraft ({})", bundle.manifest.fingerprint),
        peak_rss_mb: peak_rss_mb(),
        device_baseline_mb: baseline.map(|b| b as f64 / 1048576.0),
        device_memory_mb: gpu.as_ref().map(|g| g.peak as f64 / 1048576.0),
        load_s,
        rows,
    };
    let json = serde_json::to_string_pretty(&run)?;
    match &a.out {
        Some(p) => std::fs::write(p, json).with_context(|| p.display().to_string())?,
        None => println!("{json}"),
    }
    render::summary(&run);
    Ok(())
}
