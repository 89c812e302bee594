//! Per-plan benchmark (issue 9): on each suite's test problems, the latency of one plan
//! split into prefill (the task prompt after the cached domain prefix, and the memory
//! write), bank reconstruction (R+ and R-) and decode; in and out tokens; peak resident
//! memory and, on a GPU, peak device memory; task success. Runs on the CPU backbone
//! (`--device cpu`, our kernels) or the candle forward on a GPU (`--device cuda`); with
//! `--check` it also runs the CPU path on every problem, compares the plans, and compares
//! the base model's logits after each whole prompt with the CPU backbone's. Plans go
//! through `nesypr::runtime` (one runtime per rule, feedback after each plan), so only
//! the suites the bundle was trained on run. Writes one JSON file (machine, commit, date, settings, rows).
//!
//! `--render A.json B.json …` writes bench/results/plan.md and plan.svg from recorded
//! runs, beside the paper's device table and Fast Downward's recorded wall times
//! (bench/results/planner.json).
//!
//! Usage: cargo bench --bench device -- [--device cpu|cuda] [--dtype f16|bf16|f32]
//!   [--rule greedy|contrastive|both] [--every K] [--limit N] [--suites a,b] [--threads N]
//!   [--check] [--bundle DIR] [--max-task-tokens N] [--draft N] [--no-graphs] [--no-fused] [--out FILE]

mod render;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::DType;
use nesypr::bundle::Bundle;
use nesypr::decode::{Ablation, Rule, THETA};
use nesypr::model::device::{self, Backend, DeviceModel};
use nesypr::model::generate::prefill;
use nesypr::model::gguf::GgufFile;
use nesypr::model::kv_cache::KvCache;
use nesypr::model::llama::{Model, Scratch};
use nesypr::pddl::{Domain, Problem};
use nesypr::prompt::{self, View};
use nesypr::runtime::{Runtime, RuntimeOptions};
use nesypr::train::TrainConfig;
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

#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct PlanRow {
    pub suite: String,
    pub problem: String,
    pub rule: String,
    pub ground_s: f64,
    /// The task prompt through the model and the memory write (`memory_s`) together.
    pub prefill_s: f64,
    /// The memory write alone (runs recorded before it was split out lack it).
    #[serde(default)]
    pub memory_s: f64,
    pub reconstruct_s: f64,
    pub decode_s: f64,
    pub total_s: f64,
    pub in_tokens: usize,
    pub out_tokens: usize,
    /// Decoding passes, and plan tokens a draft had guessed (runs before drafts lack them).
    #[serde(default)]
    pub passes: usize,
    #[serde(default)]
    pub drafted: usize,
    /// Branches decoded (the CPU runtime runs one while R+ = R-).
    pub branches: usize,
    pub success: bool,
    /// The plan's text, so that two runs compare plan by plan (runs before it lack it).
    #[serde(default)]
    pub plan: String,
    /// With --check: the CPU path's plan is the same token for token.
    pub same_plan_as_cpu: Option<bool>,
    /// With --check: max |Δ| and ‖Δ‖/‖cpu‖ of the base model's logits after the whole
    /// prompt (no memory) against the CPU backbone's, the logit range, the same argmax.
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
    dtype: DType,
    rules: Vec<Rule>,
    every: usize,
    limit: Option<usize>,
    suites: Vec<String>,
    threads: usize,
    check: bool,
    out: Option<PathBuf>,
    bundle: PathBuf,
    /// The runtime's task-prompt budget (VirtualHome's prompts need up to ~3000 tokens).
    max_task_tokens: usize,
    /// Draft tokens per decoding pass (0: none; default: the backend's).
    draft: Option<usize>,
    /// On CUDA, decoding passes replayed as graphs (`--no-graphs`: launched one by one).
    graphs: bool,
    /// On CUDA, passes through the fused kernels (`--no-fused`: candle's ops).
    fused: bool,
}

fn parse() -> Result<Option<Args>> {
    let mut a = Args {
        backend: Backend::Cpu,
        dtype: DType::F16,
        rules: vec![Rule::Greedy, Rule::Contrastive { theta: THETA }],
        every: 9,
        limit: None,
        suites: SUITES.iter().map(|s| s.0.to_string()).collect(),
        threads: 2,
        check: false,
        out: None,
        bundle: Path::new(env!("CARGO_MANIFEST_DIR")).join("models/minecraft"),
        max_task_tokens: RuntimeOptions::default().max_task_tokens,
        draft: None,
        graphs: true,
        fused: true,
    };
    let mut it = std::env::args().skip(1);
    let mut render: Vec<PathBuf> = Vec::new();
    while let Some(flag) = it.next() {
        let mut value = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--device" => a.backend = value()?.parse()?,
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
            "--max-task-tokens" => a.max_task_tokens = value()?.parse()?,
            "--draft" => a.draft = Some(value()?.parse()?),
            "--no-graphs" => a.graphs = false,
            "--no-fused" => a.fused = false,
            "--render" => render.extend(it.by_ref().filter(|f| f != "--bench").map(PathBuf::from)),
            "--bench" => {}
            _ => bail!("unknown flag {flag} (see the doc comment of bench/device/main.rs)"),
        }
    }
    if !render.is_empty() {
        render::render(&render)?;
        return Ok(None);
    }
    Ok(Some(a))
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

/// The base model's next-token logits after `prompt` on both paths (no memory): the
/// tolerance check of the device forward.
struct LogitsCheck {
    model: Model,
    scratch: Scratch,
    dev: DeviceModel,
}

impl LogitsCheck {
    fn compare(&mut self, prompt: &[u32]) -> Result<(f32, f32, f32, bool)> {
        let mut cache = KvCache::new(self.model.config(), prompt.len());
        prefill(&self.model, &mut self.scratch, &mut cache, prompt, &mut ())?;
        let cpu = self.scratch.logits().to_vec();
        let mut st = self.dev.state(1, prompt.len() + 1, 1)?;
        st.reset(None)?;
        st.forward(&self.dev, prompt, true)?;
        Ok(compare(&cpu, st.logits()))
    }
}

fn runtime(a: &Args, device: Backend, ablation: Ablation) -> Result<Runtime> {
    let opts = RuntimeOptions {
        ablation,
        threads: a.threads,
        max_plan_tokens: MAX_TOKENS,
        max_task_tokens: a.max_task_tokens,
        max_draft: a.draft,
        device,
        device_dtype: a.dtype,
        device_graphs: a.graphs,
        device_fused: a.fused,
        ..RuntimeOptions::default()
    };
    Ok(Runtime::open(&a.bundle, opts)?)
}

fn main() -> Result<()> {
    // The runtime's warnings (a decoding pass that could not be captured as a graph).
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let Some(a) = parse()? else { return Ok(()) };
    let load0 = Instant::now();
    let bundle = Bundle::open(&a.bundle, None)?.0;
    let gguf = GgufFile::open(&nesypr::assets::default_gguf())?;
    let mut baseline = None;
    let dev = match a.backend {
        Backend::Cpu => None,
        b => {
            let d = b.device()?;
            baseline = device::memory_in_use(&d);
            Some(d)
        }
    };
    let mut check = match (&dev, a.check) {
        (Some(d), true) => {
            let model = Model::load(&gguf, a.threads)?;
            Some(LogitsCheck {
                scratch: model.scratch(64, 1),
                model,
                dev: DeviceModel::load(&gguf, None, d, a.dtype, 4096)?,
            })
        }
        _ => None,
    };
    let cfg: TrainConfig = toml::from_str(&bundle.manifest.training.config)?;
    let load_s = load0.elapsed().as_secs_f64();
    let load_avg = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let mut peak = 0usize;
    let mut rows = Vec::new();
    for &rule in &a.rules {
        let ablation = match rule {
            Rule::Greedy => Ablation::WithoutCp,
            Rule::Contrastive { .. } => Ablation::Full,
        };
        // A fresh runtime per rule: empty banks, filled by feedback as the tasks go by.
        let mut rt = runtime(&a, a.backend, ablation)?;
        let mut cpu = match (&dev, a.check) {
            (Some(_), true) => Some(runtime(&a, Backend::Cpu, ablation)?),
            _ => None,
        };
        for (suite, domain_file, folder) in SUITES {
            if !a.suites.iter().any(|s| s == suite) {
                continue;
            }
            if !cfg.domains.iter().any(|d| d.domain == domain_file) {
                eprintln!("{suite}: the bundle was not trained on {domain_file}; skipped");
                continue;
            }
            let domain = Domain::from_file(&nesypr::assets::dir().join(domain_file))?;
            let prefix = rt.tokenizer().encode(&prompt::domain_part(&domain))?;
            let mut files = problems(folder, a.every)?;
            if let Some(l) = a.limit {
                files.truncate(l);
            }
            for (id, file) in files.iter().enumerate() {
                let root = nesypr::assets::dir();
                let name = file
                    .strip_prefix(&root)
                    .unwrap_or(file)
                    .display()
                    .to_string();
                let p = Problem::from_file(file, &domain)?;
                let out = rt.plan(id as u64, &domain, &p)?;
                rt.feedback(id as u64, out.success())?;
                if let Some(d) = &dev
                    && let Some(m) = device::memory_in_use(d)
                {
                    peak = peak.max(m);
                }
                let cpu_out = match &mut cpu {
                    Some(c) => {
                        let o = c.plan(id as u64, &domain, &p)?;
                        c.feedback(id as u64, o.success())?;
                        Some(o)
                    }
                    None => None,
                };
                let cmp = match &mut check {
                    Some(c) if rule == a.rules[0] => {
                        let task = rt.tokenizer().encode(&prompt::task_part(
                            &domain,
                            &p,
                            &View::default(),
                        ))?;
                        let whole: Vec<u32> = prefix.iter().chain(&task).copied().collect();
                        Some(c.compare(&whole)?)
                    }
                    _ => None,
                };
                let l = out.latency;
                let row = PlanRow {
                    suite: suite.into(),
                    problem: name,
                    rule: rule_name(rule).into(),
                    ground_s: l.ground.as_secs_f64(),
                    prefill_s: (l.prefill + l.memory).as_secs_f64(),
                    memory_s: l.memory.as_secs_f64(),
                    reconstruct_s: l.reconstruct.as_secs_f64(),
                    decode_s: l.decode.as_secs_f64(),
                    total_s: l.total().as_secs_f64(),
                    in_tokens: out.tokens_in,
                    out_tokens: out.tokens_out,
                    passes: out.passes,
                    drafted: out.drafted,
                    branches: out.branches,
                    success: out.success(),
                    plan: out.text.clone(),
                    same_plan_as_cpu: cpu_out.as_ref().map(|c| c.text == out.text),
                    logits_max_abs: cmp.map(|c| c.0),
                    logits_rel_norm: cmp.map(|c| c.1),
                    logits_range: cmp.map(|c| c.2),
                    same_first_token: cmp.map(|c| c.3),
                };
                eprintln!(
                    "{:<46} {:<11} {:>7.1} ms (prefill {:.1} of which memory {:.1}, banks {:.2}, decode {:.1}) {} in / {} out ({} drafted, {} passes), {} branch(es){}{}",
                    row.problem,
                    row.rule,
                    row.total_s * 1e3,
                    row.prefill_s * 1e3,
                    row.memory_s * 1e3,
                    row.reconstruct_s * 1e3,
                    row.decode_s * 1e3,
                    row.in_tokens,
                    row.out_tokens,
                    row.drafted,
                    row.passes,
                    row.branches,
                    if row.success { " solved" } else { "" },
                    row.same_plan_as_cpu.map_or(String::new(), |s| format!(
                        " same-as-cpu={s}{}",
                        row.logits_max_abs
                            .map_or(String::new(), |m| format!(" Δmax={m:.3}"))
                    )),
                );
                rows.push(row);
            }
        }
    }
    let run = Run {
        machine: nesypr::train::machine(),
        device: match a.backend {
            Backend::Cpu => format!("cpu, {} threads", a.threads),
            Backend::Cuda(n) => match dev.as_ref().and_then(device::name) {
                Some(gpu) => format!("cuda:{n} ({gpu}), {:?}", a.dtype),
                None => format!("cuda:{n}, {:?}", a.dtype),
            },
        },
        commit: commit(),
        date: render::now_utc(),
        load_average_at_start: load_avg.trim().to_string(),
        settings: format!(
            "every {}th test problem (sorted by path){}, one runtime per rule with feedback from the validator after each plan (banks in memory, start empty), mode none, max {MAX_TOKENS} tokens, drafts of up to {} tokens{}, rules {:?}",
            a.every,
            a.limit
                .map_or(String::new(), |l| format!(", at most {l} per suite")),
            RuntimeOptions {
                device: a.backend,
                max_draft: a.draft,
                ..RuntimeOptions::default()
            }
            .draft(),
            match (a.backend, a.graphs, a.fused) {
                (Backend::Cpu, ..) => "",
                (_, true, true) => ", decoding passes as CUDA graphs of fused kernels",
                (_, true, false) => ", decoding passes as CUDA graphs of candle's ops",
                (_, false, true) => ", no CUDA graphs, fused kernels",
                (_, false, false) => ", no CUDA graphs, candle's ops",
            },
            a.rules.iter().map(|&r| rule_name(r)).collect::<Vec<_>>(),
        ),
        bundle: format!("{} ({})", a.bundle.display(), bundle.manifest.fingerprint),
        peak_rss_mb: peak_rss_mb(),
        device_baseline_mb: baseline.map(|b| b as f64 / 1048576.0),
        device_memory_mb: dev.as_ref().map(|_| peak as f64 / 1048576.0),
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
