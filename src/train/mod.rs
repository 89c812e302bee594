//! `nesypr train`: knowledge compilation (phase i). Train problems are labelled by the
//! teacher (`label`), shown as prompts (`crate::prompt`, optionally renamed and shuffled
//! for augmentation), run once through the frozen base model to keep their [`Features`],
//! and the memory module is trained on them with candle's autograd: cross-entropy on the
//! plan tokens + λ·Σ VQ loss (commitment β), AdamW, the procedure-book by EMA with dead
//! units re-seeded. Checkpoints allow resuming; the result is a bundle (`crate::bundle`).

pub mod features;
pub mod label;
pub mod score;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::bundle::{self, Base, Manifest, Training};
use crate::memory::graph::{self, FrozenTop, MemoryVars, Vq};
use crate::memory::vq::Ema;
use crate::memory::weights::{Rng, init, save_tensors};
use crate::memory::{Kind, MemoryConfig, MemoryError, MemoryWeights};
use crate::model::device::Backend;
use crate::model::gguf::GgufFile;
use crate::model::kv_cache::{KvCache, Prefix};
use crate::model::llama::Model;
use crate::model::tokenizer::Tokenizer;
use crate::pddl::{Domain, GroundTask, Problem};
use crate::prompt::{self, View};
use features::Examples;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("{path}: {msg}")]
    Config { path: PathBuf, msg: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{0}")]
    Data(String),
    #[error(transparent)]
    Memory(#[from] MemoryError),
    #[error(transparent)]
    Bundle(#[from] bundle::BundleError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Runtime(Box<crate::runtime::RuntimeError>),
}

impl From<crate::runtime::RuntimeError> for TrainError {
    fn from(e: crate::runtime::RuntimeError) -> Self {
        TrainError::Runtime(Box::new(e))
    }
}

/// The memory sizes of a training config (D comes from the base model). An adapter
/// (`kind = "adapter"`, the memory-less baseline) gives `layers` and `adapter_rank` only.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Shape {
    pub layers: Vec<usize>,
    #[serde(default)]
    pub slots: usize,
    #[serde(default)]
    pub units: usize,
    #[serde(default)]
    pub unit_dim: usize,
    #[serde(default)]
    pub key_dim: usize,
    #[serde(default)]
    pub kind: Kind,
    #[serde(default)]
    pub adapter_rank: usize,
}

impl Shape {
    /// The module's config on a base model of hidden size `hidden`.
    pub fn config(&self, hidden: usize) -> MemoryConfig {
        MemoryConfig {
            layers: self.layers.clone(),
            hidden,
            slots: self.slots,
            units: self.units,
            unit_dim: self.unit_dim,
            key_dim: self.key_dim,
            kind: self.kind,
            adapter_rank: self.adapter_rank,
        }
    }
}

/// One domain's training data.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DomainData {
    /// The domain file, relative to the asset folder.
    pub domain: String,
    /// The folder of train problems, relative to the asset folder.
    pub train: String,
    /// Only these problem files of `train`, paths relative to it, in this order (all
    /// `.pddl` files of the folder when empty).
    #[serde(default)]
    pub problems: Vec<String>,
    /// The test folder `nesypr score` uses.
    pub test: String,
    /// Named test splits: problem paths relative to `test` (VirtualHome's seen and unseen
    /// sets). `nesypr score --split NAME` scores one.
    #[serde(default)]
    pub splits: BTreeMap<String, Vec<String>>,
    /// Problems of `train` (paths relative to it) held out of training to choose settings
    /// on: `nesypr score --split val` scores them.
    #[serde(default)]
    pub val: Vec<String>,
}

impl DomainData {
    /// The folder, the problem list (empty: the whole folder) and the metric tag of the
    /// split `name`: `train` (the whole train folder, also problems a config held out),
    /// `val` (the held-out train problems), `test` or one of `splits`.
    pub fn split(&self, name: &str) -> Result<(&str, &[String], String), TrainError> {
        let tag = |f: &str| f.rsplit('/').next().unwrap_or(f).to_string();
        match name {
            "train" => Ok((&self.train, &[], tag(&self.train))),
            "val" if !self.val.is_empty() => {
                Ok((&self.train, &self.val, format!("{}_val", tag(&self.train))))
            }
            "test" => Ok((&self.test, &[], tag(&self.test))),
            _ => match self.splits.get(name) {
                Some(list) => Ok((&self.test, list, format!("{}_{name}", self.domain_tag()))),
                None => Err(TrainError::Data(format!(
                    "{}: no split `{name}`; splits: train, test{}{}",
                    self.domain,
                    if self.val.is_empty() { "" } else { ", val" },
                    self.splits
                        .keys()
                        .map(|k| format!(", {k}"))
                        .collect::<String>()
                ))),
            },
        }
    }

    fn domain_tag(&self) -> String {
        let f = self.domain.rsplit('/').next().unwrap_or(&self.domain);
        f.trim_end_matches(".pddl").to_string()
    }
}

/// Optimization settings.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Settings {
    pub seed: u64,
    pub steps: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// λ: weight of the summed VQ loss.
    pub lambda: f64,
    /// β: commitment weight inside the VQ loss.
    pub beta: f64,
    pub ema_decay: f32,
    /// Units whose EMA count falls below this are re-seeded.
    pub dead_below: f32,
    /// Random views (renamed objects, shuffled facts) per problem besides the original.
    pub augment: usize,
    pub threads: usize,
    /// Examples per optimization step (their losses averaged).
    #[serde(default = "one")]
    pub batch: usize,
    pub checkpoint_every: usize,
    /// The teacher's state limit per problem.
    pub max_states: usize,
}

fn one() -> usize {
    1
}

/// A training config: `models/NAME.toml`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainConfig {
    pub name: String,
    /// Base GGUF, relative to the asset folder.
    pub base: String,
    pub domains: Vec<DomainData>,
    pub memory: Shape,
    pub train: Settings,
}

impl TrainConfig {
    pub fn read(path: &Path) -> Result<(Self, String), TrainError> {
        let text = std::fs::read_to_string(path).map_err(|source| TrainError::Io {
            path: path.into(),
            source,
        })?;
        let cfg = toml::from_str(&text).map_err(|e| TrainError::Config {
            path: path.into(),
            msg: e.to_string(),
        })?;
        Ok((cfg, text))
    }
}

/// A domain ready to prompt: parsed, with its knowledge prefix run once.
pub struct PreparedDomain {
    pub file: String,
    pub domain: Domain,
    pub prefix_tokens: Vec<u32>,
    pub prefix: Arc<Prefix>,
}

/// Parses the domain and computes its knowledge prefix's keys and values.
pub fn prepare_domain(
    model: &Model,
    tok: &Tokenizer,
    file: &str,
) -> Result<PreparedDomain, TrainError> {
    let path = crate::assets::dir().join(file);
    let domain = Domain::from_file(&path).map_err(|e| TrainError::Data(e.to_string()))?;
    let prefix_tokens = tok
        .encode(&prompt::domain_part(&domain))
        .map_err(|e| TrainError::Data(e.to_string()))?;
    let mut cache = KvCache::new(model.config(), prefix_tokens.len());
    let mut scratch = model.scratch(64, 1);
    crate::model::generate::prefill(model, &mut scratch, &mut cache, &prefix_tokens, &mut ())
        .map_err(|e| TrainError::Data(e.to_string()))?;
    Ok(PreparedDomain {
        file: file.into(),
        domain,
        prefix_tokens,
        prefix: cache.freeze_with_key_columns(),
    })
}

/// The problem files of a folder under the asset folder: those of `only` (paths relative
/// to it, in that order), or every `.pddl` file of it sorted by name (numerically where
/// names differ only in a number).
pub fn problem_files(folder: &str, only: &[String]) -> Result<Vec<PathBuf>, TrainError> {
    let dir = crate::assets::dir().join(folder);
    if !only.is_empty() {
        return Ok(only.iter().map(|o| dir.join(o)).collect());
    }
    let rd = std::fs::read_dir(&dir).map_err(|source| TrainError::Io {
        path: dir.clone(),
        source,
    })?;
    let mut files: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "pddl"))
        .collect();
    let key = |p: &PathBuf| {
        let s = p
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        let digits: String = s.chars().filter(|c| c.is_ascii_digit()).collect();
        (digits.parse::<u64>().unwrap_or(0), s)
    };
    files.sort_by_key(key);
    Ok(files)
}

/// A problem file's name as recorded: its path relative to `folder`'s asset directory.
fn problem_name(folder: &str, file: &Path) -> String {
    let dir = crate::assets::dir().join(folder);
    file.strip_prefix(&dir)
        .unwrap_or(file)
        .to_string_lossy()
        .to_string()
}

/// Tokens of an example: prefix ++ task ++ plan, and the position of the plan marker.
pub fn example_tokens(
    tok: &Tokenizer,
    d: &PreparedDomain,
    task_text: &str,
    plan_text: Option<&str>,
) -> Result<(Vec<u32>, usize), TrainError> {
    let enc = |s: &str| tok.encode(s).map_err(|e| TrainError::Data(e.to_string()));
    let mut tokens = d.prefix_tokens.clone();
    tokens.extend(enc(task_text)?);
    let plan_start = tokens.len() - 1;
    if let Some(p) = plan_text {
        tokens.extend(enc(p)?);
    }
    Ok((tokens, plan_start))
}

/// The checkpoint: parameters, AdamW moments, book and EMA state, step and generator.
#[derive(Debug, Serialize, Deserialize)]
struct CheckpointState {
    step: usize,
    rng: u64,
    ema_counts: Vec<f32>,
    order: Vec<usize>,
}

struct AdamW {
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: usize,
}

impl AdamW {
    fn new(vars: &[(String, Var)]) -> Result<Self, TrainError> {
        let z = |v: &Var| v.as_tensor().zeros_like();
        Ok(Self {
            m: vars.iter().map(|(_, v)| z(v)).collect::<Result<_, _>>()?,
            v: vars.iter().map(|(_, v)| z(v)).collect::<Result<_, _>>()?,
            t: 0,
        })
    }

    /// One decoupled-weight-decay Adam step (β1 0.9, β2 0.999, ε 1e-8).
    fn step(
        &mut self,
        vars: &[(String, Var)],
        grads: &candle_core::backprop::GradStore,
        lr: f64,
        wd: f64,
    ) -> Result<(), TrainError> {
        let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8f64);
        self.t += 1;
        let (c1, c2) = (1.0 - b1.powi(self.t as i32), 1.0 - b2.powi(self.t as i32));
        for (i, (_, var)) in vars.iter().enumerate() {
            let Some(g) = grads.get(var) else { continue };
            // Detached: the moments must not keep this step's graph alive.
            let g = g.detach();
            self.m[i] = ((&self.m[i] * b1)? + (&g * (1.0 - b1))?)?.detach();
            self.v[i] = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?.detach();
            let mh = (&self.m[i] / c1)?;
            let vh = (&self.v[i] / c2)?;
            let upd = (mh / (vh.sqrt()? + eps)?)?;
            let w = var.as_tensor();
            let next = ((w * (1.0 - lr * wd))? - (upd * lr)?)?.detach();
            var.set(&next)?;
        }
        Ok(())
    }
}

/// The folder, beside the training config, where examples' features are cached.
pub const FEATURE_CACHE: &str = ".features";

/// What a training run reports.
pub struct Report {
    pub manifest: Manifest,
    pub out: PathBuf,
}

/// Builds the training examples of every domain: labelled, viewed, tokenized, and, with
/// `cache`, their base-model features, computed or found in that folder (without, the
/// device computes them at each step: `Examples::Tokens`). Returns the training
/// examples, the held-out validation problems' examples (their original views) and the
/// data record.
fn build_data(
    cfg: &TrainConfig,
    mem: &MemoryConfig,
    model: &Model,
    tok: &Tokenizer,
    base_sha: &str,
    cache: Option<&Path>,
) -> Result<(Examples, Examples, Training), TrainError> {
    let data = |e: &dyn std::fmt::Display| TrainError::Data(e.to_string());
    let mut record = Training::default();
    let mut examples = Vec::new();
    let (mut files, mut live) = ([Vec::new(), Vec::new()], [Vec::new(), Vec::new()]);
    for dd in &cfg.domains {
        let pd = prepare_domain(model, tok, &dd.domain)?;
        let mut used = Vec::new();
        for file in problem_files(&dd.train, &dd.problems)? {
            let name = problem_name(&dd.train, &file);
            let held = dd.val.contains(&name);
            let p = Problem::from_file(&file, &pd.domain).map_err(|e| data(&e))?;
            let task = GroundTask::new(&pd.domain, &p).map_err(|e| data(&e))?;
            let Some(label) = label::label(&task, cfg.train.max_states) else {
                if !held {
                    record.unsolved.push(format!("{}/{name}", dd.train));
                }
                continue;
            };
            if held {
                let t = prompt::task_part(&pd.domain, &p, &View::default());
                let pl = prompt::plan_part(&task, &label.ops, &View::default());
                let (tokens, at) = example_tokens(tok, &pd, &t, Some(&pl))?;
                examples.push((tokens, at, 1));
                continue;
            }
            record.optimal_labels += label.optimal as usize;
            let plan = label.ops;
            let mut views = vec![View::default()];
            // Each problem's views come from its own generator, so that a larger `augment`
            // keeps the views of a smaller one (and their cached features).
            let mut rng = view_rng(cfg.train.seed, &dd.domain, &name);
            views.extend(
                (0..cfg.train.augment).map(|_| prompt::random_view(&pd.domain, &p, &mut rng)),
            );
            for v in views {
                let t = prompt::task_part(&pd.domain, &p, &v);
                let pl = prompt::plan_part(&task, &plan, &v);
                let (tokens, at) = example_tokens(tok, &pd, &t, Some(&pl))?;
                examples.push((tokens, at, 0));
            }
            used.push(name);
        }
        record.problems.insert(dd.domain.clone(), used);
        let from = pd.prefix_tokens.len();
        let Some(cache) = cache else {
            for (tokens, plan_start, set) in examples.drain(..) {
                if set == 0 {
                    record.examples += 1;
                    record.tokens += tokens.len();
                }
                live[set].push(graph::TokenExample {
                    tokens,
                    plan_start,
                    from,
                });
            }
            continue;
        };
        let bar = progress(
            examples.len() as u64,
            &format!("features {}", pd.domain.name),
        );
        let mut scratch = model.scratch(64, 1);
        for (tokens, plan_start, set) in examples.drain(..) {
            if set == 0 {
                record.examples += 1;
                record.tokens += tokens.len();
            }
            let path = features::path(cache, base_sha, &mem.layers, from, &tokens, plan_start);
            if !path.exists() {
                let f = graph::extract(
                    model,
                    &mut scratch,
                    mem,
                    Some(&pd.prefix),
                    &tokens,
                    plan_start,
                )?;
                features::write(&path, &f)?;
            }
            bar.inc(1);
            files[set].push(path);
        }
        bar.finish();
    }
    if cache.is_none() {
        let [train, val] = live;
        return Ok((Examples::Tokens(train), Examples::Tokens(val), record));
    }
    let [train, val] = files;
    Ok((Examples::OnDisk(train), Examples::OnDisk(val), record))
}

/// The generator of one problem's augmentation views: seeded by the training seed and a
/// hash of the domain and problem names.
fn view_rng(seed: u64, domain: &str, problem: &str) -> Rng {
    use sha2::{Digest, Sha256};
    let h = Sha256::digest(format!("{domain}\n{problem}").as_bytes());
    let mut b = [0u8; 8];
    b.copy_from_slice(&h[..8]);
    Rng::new(seed ^ u64::from_le_bytes(b))
}

fn progress(n: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(n);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{what} {{bar:30}} {{pos}}/{{len}} {{elapsed}} eta {{eta}} {{msg}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar
}

/// How `nesypr train` runs (not part of the recorded config).
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Bundle folder (default `models/NAME/` beside the config).
    pub out: Option<PathBuf>,
    /// Continue from `out/checkpoint/`.
    pub resume: bool,
    /// On `Backend::Cuda` the whole graph runs on that GPU, which also computes every
    /// batch's features (no feature cache); on the CPU the backbone computes each
    /// example's features once into the cache beside the config.
    pub backend: Backend,
    /// Stop the optimization after this many seconds (a lent machine's limit); the
    /// manifest records the steps done.
    pub time_limit_s: Option<f64>,
}

/// Trains the bundle of `config_path`.
pub fn train(config_path: &Path, opts: &RunOptions) -> Result<Report, TrainError> {
    let (out, resume, backend) = (opts.out.as_deref(), opts.resume, opts.backend);
    let start = Instant::now();
    let dev = match backend {
        Backend::Cpu => Device::Cpu,
        b => {
            // TF32 products: the frozen weights are f32 (the features' precision matters
            // more than the products' last bits; bf16/f16 weights would overflow the
            // residual stream's squares in the norms).
            candle_core::cuda::set_gemm_reduced_precision_f32(true);
            b.device().map_err(|e| TrainError::Data(e.to_string()))?
        }
    };
    let (cfg, text) = TrainConfig::read(config_path)?;
    let out = out.map_or_else(|| config_path.with_file_name(&cfg.name), Path::to_path_buf);
    let gguf_path = bundle::base_path(&cfg.base);
    let g = GgufFile::open(&gguf_path).map_err(|e| TrainError::Data(e.to_string()))?;
    let model = Model::load(&g, cfg.train.threads).map_err(|e| TrainError::Data(e.to_string()))?;
    let tok = Tokenizer::from_gguf(&g).map_err(|e| TrainError::Data(e.to_string()))?;
    let mc = model.config().clone();
    let mem = cfg.memory.config(mc.hidden);
    mem.check(mc.layers)?;
    let s = &cfg.train;
    let t0 = Instant::now();
    let base_sha = bundle::sha256_file(&gguf_path)?;
    let cache = config_path.with_file_name(FEATURE_CACHE);
    let cache = dev.is_cpu().then_some(cache.as_path());
    let (feats, val, mut record) = build_data(&cfg, &mem, &model, &tok, &base_sha, cache)?;
    record.features_s = t0.elapsed().as_secs_f64();
    eprintln!(
        "{} examples' features in {:.0} s",
        feats.len(),
        record.features_s
    );
    if feats.is_empty() {
        return Err(TrainError::Data(
            "no training example (no train problem solved)".into(),
        ));
    }
    // The device extracts features itself: it needs the blocks below the memory too.
    let first = if dev.is_cpu() { mem.layers[0] + 1 } else { 0 };
    let top = FrozenTop::load(&gguf_path, &mc, first, DType::F32, &dev)?;

    let ckpt = out.join("checkpoint");
    let mut tr = if resume && ckpt.join("state.toml").exists() {
        Trainer::load(&ckpt, &mem, s, &dev)?
    } else {
        Trainer::new(&mem, s, &dev)?
    };
    let t1 = Instant::now();
    let bar = progress(s.steps as u64, "train");
    bar.set_position(tr.step as u64);
    let (mut run_ce, mut run_vq) = (f64::NAN, f64::NAN);
    while tr.step < s.steps {
        if opts
            .time_limit_s
            .is_some_and(|l| t1.elapsed().as_secs_f64() > l)
        {
            eprintln!("time limit: stopped after {} of {} steps", tr.step, s.steps);
            break;
        }
        let (ce, vq) = tr.step(&top, &feats, s)?;
        run_ce = if run_ce.is_nan() {
            ce
        } else {
            0.98 * run_ce + 0.02 * ce
        };
        run_vq = if run_vq.is_nan() {
            vq
        } else {
            0.98 * run_vq + 0.02 * vq
        };
        bar.set_position(tr.step as u64);
        bar.set_message(format!("ce {run_ce:.4} vq {run_vq:.4}"));
        if tr.step % s.checkpoint_every.max(1) == 0 || tr.step == s.steps {
            if bar.is_hidden() {
                eprintln!(
                    "step {} of {}: running ce {run_ce:.4}, vq {run_vq:.4} ({:.0} s)",
                    tr.step,
                    s.steps,
                    t1.elapsed().as_secs_f64()
                );
            }
            tr.save(&ckpt)?;
        }
    }
    bar.finish();
    record.steps_s = t1.elapsed().as_secs_f64();
    let (ce, vq, usage) = tr.evaluate(&top, &feats, s)?;
    if !val.is_empty() {
        let (vce, vvq, _) = tr.evaluate(&top, &val, s)?;
        eprintln!(
            "validation ({} problems): ce {vce:.4}, vq {vvq:.4}",
            val.len()
        );
        record.val_ce = Some(vce);
    }
    let total: usize = usage.iter().sum();
    let entropy: f64 = usage
        .iter()
        .filter(|&&c| c > 0)
        .map(|&c| {
            let p = c as f64 / total as f64;
            -p * p.ln()
        })
        .sum();
    let vars = &tr.vars;
    record.final_ce = ce;
    record.final_vq = vq;
    record.units_used = usage.iter().filter(|&&c| c > 0).count();
    record.unit_perplexity = entropy.exp();
    record.config = text;
    record.steps = tr.step;
    record.seed = s.seed;
    record.wall_s = start.elapsed().as_secs_f64();
    record.machine = match backend {
        Backend::Cpu => machine(),
        b => format!("{}; graph on {b:?}", machine()),
    };
    let weights = MemoryWeights::from_tensors(mem.clone(), &vars.tensors()?)?;
    let manifest = Manifest {
        format: bundle::BUNDLE_FORMAT,
        name: cfg.name.clone(),
        prompt_format: prompt::FORMAT_VERSION,
        fingerprint: String::new(),
        base: Base {
            file: cfg.base.clone(),
            sha256: base_sha,
            architecture: mc.arch.clone(),
            blocks: mc.layers,
            hidden: mc.hidden,
        },
        memory: mem,
        training: record,
        metrics: BTreeMap::new(),
    };
    let manifest = bundle::save(&out, manifest, &weights)?;
    Ok(Report { manifest, out })
}

/// The optimization state: parameters, AdamW moments, the book's EMA, the step, the
/// generator and the epoch's remaining order.
pub struct Trainer {
    pub vars: MemoryVars,
    ema: Ema,
    adam: AdamW,
    pub step: usize,
    rng: Rng,
    order: Vec<usize>,
}

impl Trainer {
    /// Seeded initial parameters; every unit of the book starts dead, so the first step
    /// seeds the book from real chunks of M.
    pub fn new(mem: &MemoryConfig, s: &Settings, dev: &Device) -> Result<Self, TrainError> {
        let vars = MemoryVars::new(mem.clone(), &init(mem, s.seed), DType::F32, dev)?;
        let mut ema = Ema::new(&vars.book, mem.unit_dim, s.ema_decay, s.dead_below);
        ema.counts.fill(0.0);
        let adam = AdamW::new(&vars.vars)?;
        Ok(Self {
            vars,
            ema,
            adam,
            step: 0,
            rng: Rng::new(s.seed ^ 0x5EED),
            order: Vec::new(),
        })
    }

    /// One step on the next `s.batch` examples of shuffled epochs; returns the batch's
    /// CE and VQ loss.
    pub fn step(
        &mut self,
        top: &FrozenTop,
        feats: &Examples,
        s: &Settings,
    ) -> Result<(f64, f64), TrainError> {
        let mut picked = Vec::with_capacity(s.batch.max(1));
        while picked.len() < s.batch.max(1) {
            if self.order.is_empty() {
                self.order = (0..feats.len()).collect();
                for i in (1..self.order.len()).rev() {
                    self.order.swap(i, self.rng.below(i + 1));
                }
            }
            let Some(i) = self.order.pop() else {
                return Err(TrainError::Data("no training example".into()));
            };
            picked.push(i);
        }
        let batch = feats.batch(top, &self.vars.cfg, &picked)?;
        let (losses, _) = graph::forward(top, &self.vars, &batch, Vq::StraightThrough)?;
        // The codebook term ‖sg(M) − R‖² has no gradient (C follows the EMA).
        let total = (&losses.ce + (&losses.vq * (s.lambda * s.beta))?)?;
        let grads = total.backward()?;
        self.adam
            .step(&self.vars.vars, &grads, s.lr, s.weight_decay)?;
        let (mut chunks, mut codes) = (Vec::new(), Vec::new());
        for w in &losses.written {
            chunks.extend_from_slice(&w.m);
            codes.extend_from_slice(&w.codes);
        }
        let rng = &mut self.rng;
        let d = self.vars.cfg.unit_dim;
        if !self.vars.cfg.is_adapter() {
            self.ema
                .update(&mut self.vars.book, d, &chunks, &codes, &mut |_| {
                    rng.below(usize::MAX)
                });
        }
        self.step += 1;
        Ok((
            losses.ce.to_scalar::<f32>()? as f64,
            losses.vq.to_scalar::<f32>()? as f64 * (1.0 + s.beta),
        ))
    }

    /// Mean CE and VQ loss over `feats`, and how often each unit was chosen.
    pub fn evaluate(
        &self,
        top: &FrozenTop,
        feats: &Examples,
        s: &Settings,
    ) -> Result<(f64, f64, Vec<usize>), TrainError> {
        let (mut ce, mut vq) = (0.0, 0.0);
        let mut usage = vec![0usize; self.vars.cfg.units];
        let all: Vec<usize> = (0..feats.len()).collect();
        for idx in all.chunks(s.batch.max(1)) {
            let batch = feats.batch(top, &self.vars.cfg, idx)?;
            let (l, _) = graph::forward(top, &self.vars, &batch, Vq::StraightThrough)?;
            let k = idx.len() as f64;
            ce += l.ce.to_scalar::<f32>()? as f64 * k;
            vq += l.vq.to_scalar::<f32>()? as f64 * (1.0 + s.beta) * k;
            for w in &l.written {
                for &c in &w.codes {
                    usage[c as usize] += 1;
                }
            }
        }
        let n = feats.len().max(1) as f64;
        Ok((ce / n, vq / n, usage))
    }

    /// Writes the checkpoint (tensors first, beside and renamed, then the state).
    pub fn save(&self, dir: &Path) -> Result<(), TrainError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| TrainError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let mut t = self.vars.tensors()?;
        for (i, (name, _)) in self.vars.vars.iter().enumerate() {
            for (tag, m) in [("adam_m", &self.adam.m[i]), ("adam_v", &self.adam.v[i])] {
                t.push((
                    format!("{tag}.{name}"),
                    m.dims().to_vec(),
                    m.flatten_all()?.to_vec1()?,
                ));
            }
        }
        t.push((
            "ema_sums".into(),
            vec![self.ema.sums.len()],
            self.ema.sums.clone(),
        ));
        let tmp = dir.join("params.safetensors.tmp");
        save_tensors(&t, &tmp)?;
        std::fs::rename(&tmp, dir.join("params.safetensors")).map_err(io(&tmp))?;
        let state = CheckpointState {
            step: self.step,
            rng: self.rng.state(),
            ema_counts: self.ema.counts.clone(),
            order: self.order.clone(),
        };
        let st = toml::to_string(&state).map_err(|e| TrainError::Data(e.to_string()))?;
        let stp = dir.join("state.toml");
        std::fs::write(&stp, st).map_err(io(&stp))
    }

    /// Reads a checkpoint written by [`Trainer::save`].
    pub fn load(
        dir: &Path,
        mem: &MemoryConfig,
        s: &Settings,
        dev: &Device,
    ) -> Result<Self, TrainError> {
        let stp = dir.join("state.toml");
        let text = std::fs::read_to_string(&stp).map_err(|source| TrainError::Io {
            path: stp.clone(),
            source,
        })?;
        let state: CheckpointState = toml::from_str(&text).map_err(|e| TrainError::Config {
            path: stp.clone(),
            msg: e.to_string(),
        })?;
        let all = candle_core::safetensors::load(
            dir.join("params.safetensors"),
            &candle_core::Device::Cpu,
        )?;
        let get = |n: &str| -> Result<Tensor, TrainError> {
            all.get(n).cloned().ok_or_else(|| {
                TrainError::Data(format!("checkpoint {}: no tensor {n}", dir.display()))
            })
        };
        let mut tensors = Vec::new();
        for (name, shape) in mem.tensors() {
            let t = get(&name)?;
            tensors.push((name, shape, t.flatten_all()?.to_vec1::<f32>()?));
        }
        let vars = MemoryVars::new(mem.clone(), &tensors, DType::F32, dev)?;
        let mut adam = AdamW::new(&vars.vars)?;
        for (i, (name, _)) in vars.vars.iter().enumerate() {
            adam.m[i] = get(&format!("adam_m.{name}"))?.to_device(dev)?;
            adam.v[i] = get(&format!("adam_v.{name}"))?.to_device(dev)?;
        }
        adam.t = state.step;
        let mut ema = Ema::new(&vars.book, mem.unit_dim, s.ema_decay, s.dead_below);
        ema.sums = get("ema_sums")?.to_vec1()?;
        ema.counts = state.ema_counts;
        Ok(Self {
            vars,
            ema,
            adam,
            step: state.step,
            rng: Rng::new(state.rng),
            order: state.order,
        })
    }
}

/// The machine, for the record: CPU model and core count.
pub fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cpu}, {cores} cores")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::memory::tests::{VOCAB, tiny_adapter_cfg, tiny_cfg, tiny_gguf};

    fn settings() -> Settings {
        Settings {
            seed: 1,
            steps: 240,
            lr: 1e-2,
            weight_decay: 0.0,
            lambda: 1.0,
            beta: 0.25,
            ema_decay: 0.99,
            dead_below: 0.01,
            augment: 0,
            threads: 1,
            batch: 1,
            checkpoint_every: 100,
            max_states: 1000,
        }
    }

    #[test]
    fn tiny_training_lowers_the_loss_and_resumes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tiny.gguf");
        let t = tiny_gguf(&path, 3);
        let g = GgufFile::open(&path).unwrap();
        let model = Model::load(&g, 1).unwrap();
        let mem = tiny_cfg();
        let mut rng = Rng::new(7);
        let mut scratch = model.scratch(16, 1);
        // Six examples: random prompts, each with its own random 8-token "plan".
        let feats: Vec<graph::Features> = (0..6)
            .map(|_| {
                let tokens: Vec<u32> = (0..24).map(|_| rng.below(VOCAB) as u32).collect();
                graph::extract(&model, &mut scratch, &mem, None, &tokens, 15).unwrap()
            })
            .collect();
        let feats = Examples::InMemory(feats);
        let cpu = &Device::Cpu;
        let top = FrozenTop::from_tensors(model.config(), mem.layers[0] + 1, &t, DType::F32, cpu)
            .unwrap();
        let s = settings();
        let mut tr = Trainer::new(&mem, &s, cpu).unwrap();
        let (before, ..) = tr.evaluate(&top, &feats, &s).unwrap();
        while tr.step < s.steps {
            tr.step(&top, &feats, &s).unwrap();
        }
        let (after, vq, usage) = tr.evaluate(&top, &feats, &s).unwrap();
        assert!(after < before / 5.0, "cross-entropy {before} → {after}");
        assert!(vq.is_finite());
        assert!(usage.iter().filter(|&&c| c > 0).count() > 1);
        // A checkpoint resumes to the same state: the next steps agree exactly.
        let ck = dir.path().join("ck");
        tr.save(&ck).unwrap();
        let mut back = Trainer::load(&ck, &mem, &s, cpu).unwrap();
        let a = tr.step(&top, &feats, &s).unwrap();
        let b = back.step(&top, &feats, &s).unwrap();
        assert_eq!(a, b);
        assert_eq!(tr.vars.book, back.vars.book);
    }
    #[test]
    fn tiny_adapter_training_lowers_the_loss_and_resumes() {
        // The memory-less baseline on the same kind of data: CE only, no book.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tiny.gguf");
        let t = tiny_gguf(&path, 3);
        let g = GgufFile::open(&path).unwrap();
        let model = Model::load(&g, 1).unwrap();
        let mem = tiny_adapter_cfg();
        let mut rng = Rng::new(7);
        let mut scratch = model.scratch(16, 1);
        let feats: Vec<graph::Features> = (0..6)
            .map(|_| {
                let tokens: Vec<u32> = (0..24).map(|_| rng.below(VOCAB) as u32).collect();
                graph::extract(&model, &mut scratch, &mem, None, &tokens, 15).unwrap()
            })
            .collect();
        let feats = Examples::InMemory(feats);
        let cpu = &Device::Cpu;
        let top = FrozenTop::from_tensors(model.config(), mem.layers[0] + 1, &t, DType::F32, cpu)
            .unwrap();
        let s = Settings {
            steps: 120,
            ..settings()
        };
        let mut tr = Trainer::new(&mem, &s, cpu).unwrap();
        let (before, ..) = tr.evaluate(&top, &feats, &s).unwrap();
        while tr.step < s.steps {
            let (_, vq) = tr.step(&top, &feats, &s).unwrap();
            assert_eq!(vq, 0.0);
        }
        let (after, vq, usage) = tr.evaluate(&top, &feats, &s).unwrap();
        assert!(after < before / 3.0, "cross-entropy {before} → {after}");
        assert_eq!(vq, 0.0);
        assert!(usage.is_empty());
        assert!(tr.vars.book.is_empty());
        let ck = dir.path().join("ck");
        tr.save(&ck).unwrap();
        let mut back = Trainer::load(&ck, &mem, &s, cpu).unwrap();
        assert_eq!(
            tr.step(&top, &feats, &s).unwrap(),
            back.step(&top, &feats, &s).unwrap()
        );
    }

    #[test]
    fn the_adapter_configs_copy_their_memory_configs() {
        // Same data, layers and [train] settings (but the steps: a run on the GPU stops at
        // its --time-limit, and each config records the steps its bundle had); an adapter of
        // the memory's budget.
        for n in [
            "minecraft",
            "rearrangement",
            "glibrearrangement",
            "virtualhome",
        ] {
            let read = |f: String| TrainConfig::read(&Path::new("models").join(f)).unwrap().0;
            let (m, a) = (read(format!("{n}.toml")), read(format!("{n}-adapter.toml")));
            assert_eq!(a.name, format!("{n}-adapter"));
            assert_eq!(a.memory.kind, Kind::Adapter, "{n}");
            assert_eq!(a.memory.layers, m.memory.layers, "{n}");
            let same_steps = Settings {
                steps: m.train.steps,
                ..a.train.clone()
            };
            assert_eq!(format!("{same_steps:?}"), format!("{:?}", m.train), "{n}");
            assert_eq!(
                format!("{:?}", a.domains),
                format!("{:?}", m.domains),
                "{n}"
            );
            assert_eq!(a.base, m.base);
            let (cm, ca) = (m.memory.config(576), a.memory.config(576));
            ca.check(30).unwrap();
            let (pm, pa) = (cm.parameters_per_layer(), ca.parameters_per_layer());
            assert!(
                pa.abs_diff(pm) * 100 < pm,
                "{n}: {pa} vs {pm} parameters a layer"
            );
        }
    }

    #[test]
    fn tiny_training_on_token_batches() {
        // The GPU path on candle's CPU device: features computed by the top for each
        // batch of three token examples.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tiny.gguf");
        let t = tiny_gguf(&path, 4);
        let g = GgufFile::open(&path).unwrap();
        let model = Model::load(&g, 1).unwrap();
        let mem = tiny_cfg();
        let mut rng = Rng::new(9);
        let examples: Vec<graph::TokenExample> = (0..6)
            .map(|i| {
                let n = 20 + i;
                let tokens: Vec<u32> = (0..n).map(|_| rng.below(VOCAB) as u32).collect();
                graph::TokenExample {
                    tokens,
                    plan_start: 12 + i % 3,
                    from: 2,
                }
            })
            .collect();
        let feats = Examples::Tokens(examples);
        let cpu = &Device::Cpu;
        let top = FrozenTop::from_tensors(model.config(), 0, &t, DType::F32, cpu).unwrap();
        let s = Settings {
            batch: 3,
            steps: 120,
            ..settings()
        };
        let mut tr = Trainer::new(&mem, &s, cpu).unwrap();
        let (before, ..) = tr.evaluate(&top, &feats, &s).unwrap();
        while tr.step < s.steps {
            tr.step(&top, &feats, &s).unwrap();
        }
        let (after, ..) = tr.evaluate(&top, &feats, &s).unwrap();
        assert!(after < before / 3.0, "cross-entropy {before} → {after}");
    }
}
