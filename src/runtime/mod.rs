//! The planning runtime (phase ii, the paper's Algorithm 2): one bundle opened once — the
//! mapped GGUF, the memory weights, the tokenizer, the procedure banks M+ and M-, and each
//! trained domain's knowledge prefix prefilled once — and two operations on it:
//!
//! - [`Runtime::plan`] grounds a task, prompts the model with it, writes the working memory
//!   M from the prompt once, reconstructs R+ and R- from the banks, and decodes the plan
//!   (contrastive over the two branches as one batch, or greedy for the ablations that run
//!   one branch), then keeps the plan's procedures for the task id until its feedback;
//! - [`Runtime::feedback`] adds the task's R+ to M+ on success or its R- to M- on failure
//!   (persisted when the banks have a file).
//!
//! Every buffer that decoding uses is sized in [`Runtime::open`]; a plan allocates only
//! per request (grounding, the constraint automaton, the prompt), never per token.
//! docs/runtime.md has the flow and the measured latency.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::bank::{
    BankError, Banks, FeedbackReport, Fingerprint, Gram, Outcome, Pending, Polarity,
    Reconstruction, Shape, TaskId,
};
use crate::bundle::{Bundle, BundleError};
use crate::decode::{
    Ablation, Automaton, Constraint, ConstraintError, DecodeError, Decoder, DeviceBranches, End,
    Mode, Procedure, Rule,
};
use crate::memory::{AdapterHook, MemoryError, MemoryHook, MemoryWeights};
use crate::model::device::{
    Backend, DeviceError, DeviceModel, DevicePrefix, DeviceState, outside_captures,
};
use crate::model::generate::{Stop, prefill};
use crate::model::gguf::{GgufError, GgufFile};
use crate::model::kv_cache::{KvCache, Prefix};
use crate::model::llama::{BlockHook, Model, ModelError, Row, Scratch};
use crate::model::tokenizer::{Tokenizer, TokenizerError};
use crate::pddl::{Domain, GroundError, GroundTask, Problem, Step, Validation};
use crate::prompt::{self, View};
use crate::train::{self, TrainConfig, TrainError};

/// Entries per memory layer in each of M+ and M- unless the options say otherwise.
pub const DEFAULT_BANK_CAPACITY: usize = 4096;

/// Rows per forward pass of a prompt: the tiled matmuls widen each weight group once per
/// chunk, and each chunk costs the threads a few waits per block.
const PREFILL_CHUNK: usize = 128;
/// Draft tokens per pass on a GPU by default: its decoding passes cost their kernel
/// launches, nearly whatever their rows (docs/decode.md, "Drafts").
pub const GPU_MAX_DRAFT: usize = 6;

/// Everything that can stop the runtime; each message says what to do.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    #[error(transparent)]
    Bundle(#[from] BundleError),
    #[error(transparent)]
    Gguf(#[from] GgufError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Tokenizer(#[from] TokenizerError),
    #[error(transparent)]
    Memory(#[from] MemoryError),
    #[error(transparent)]
    Bank(#[from] BankError),
    #[error(transparent)]
    Decode(#[from] DecodeError),
    #[error(transparent)]
    Constraint(#[from] ConstraintError),
    #[error(
        "task {problem}: every object a fact or the goal names must be declared in the \
         problem's :objects or be a constant of the domain: {source}"
    )]
    Task {
        problem: String,
        #[source]
        source: GroundError,
    },
    #[error(transparent)]
    Device(#[from] DeviceError),
    #[error("{bundle}: {source}")]
    Domains {
        bundle: PathBuf,
        #[source]
        source: TrainError,
    },
    #[error("{bundle}: the manifest's fingerprint '{fingerprint}' is not 64 hex digits")]
    Fingerprint {
        bundle: PathBuf,
        fingerprint: String,
    },
    #[error(
        "domain '{name}' is not one this bundle was trained on ({known}); plan with a bundle \
         trained on it (nesypr train)"
    )]
    UnknownDomain { name: String, known: String },
    #[error(
        "no plan is waiting for feedback on task {task}: feedback applies once, to one of the \
         last {capacity} plans (plan the task first)"
    )]
    UnknownTask { task: TaskId, capacity: usize },
    #[error(
        "task {problem}: its prompt has {tokens} tokens, this runtime holds {max} \
         (raise it: --max-task-tokens of nesypr score and eval, RuntimeOptions::max_task_tokens; \
         or send a smaller problem)"
    )]
    TaskTooLong {
        problem: String,
        tokens: usize,
        max: usize,
    },
    #[error("runtime options: {0}")]
    Options(String),
}

/// How the runtime plans. `Default` is the paper's NeSyPr: contrastive planning with both
/// banks, no decoding constraint, banks in memory only.
#[derive(Debug, Clone, PartialEq)]
pub struct RuntimeOptions {
    /// The bank file (created if missing); `None` keeps the banks in memory only.
    pub banks: Option<PathBuf>,
    /// Decoding constraint (DESIGN.md D5).
    pub constrain: Mode,
    /// Which procedures the branches read and how tokens are chosen.
    pub ablation: Ablation,
    /// "w/o the procedure-book": the plan reads M in place of R (one branch only).
    pub without_book: bool,
    /// The base model alone, without the bundle's memory (a baseline).
    pub without_memory: bool,
    pub threads: usize,
    /// Tokens a plan may have (its end token excluded).
    pub max_plan_tokens: usize,
    /// Draft tokens each decoding pass checks besides the chosen one (prompt lookup,
    /// `decode::draft`): the plan is the same, in fewer passes. 0 turns drafts off; `None`
    /// is the backend's default ([`RuntimeOptions::draft`]).
    pub max_draft: Option<usize>,
    /// Closed loop: stop after this many actions.
    pub max_actions: Option<usize>,
    /// Tokens a task's part of the prompt (objects, observation, goal) may have.
    pub max_task_tokens: usize,
    /// Entries per memory layer in each of M+ and M- (a bank file records its own: a file
    /// made with another capacity is refused).
    pub bank_capacity: usize,
    /// Plans kept waiting for their feedback (the oldest is forgotten first).
    pub pending: usize,
    /// Where the model runs: our CPU kernels, or the candle forward on a GPU
    /// (docs/device.md; needs a build with `--features cuda`).
    pub device: Backend,
    /// The GPU path's weight and activation type (f16, bf16 or f32).
    pub device_dtype: candle_core::DType,
    /// On CUDA, decoding passes replayed as captured graphs
    /// (`DeviceState::set_graphs`; docs/device.md, "Graphs"): the same plans, fewer launches.
    pub device_graphs: bool,
    /// On CUDA, decoding and prompt passes through the fused kernels
    /// (`DeviceState::set_fused`; docs/device.md, "Fused kernels and the warm-up"): about
    /// half the launches of a pass, and a prompt shared by the branches run once.
    pub device_fused: bool,
}

impl RuntimeOptions {
    /// Draft tokens per decoding pass: [`RuntimeOptions::max_draft`], or by default none on
    /// the CPU, where a pass of several rows costs about what the passes it saves did
    /// (docs/decode.md, "Drafts"), and [`GPU_MAX_DRAFT`] on a GPU.
    pub fn draft(&self) -> usize {
        self.max_draft.unwrap_or(match self.device {
            Backend::Cpu => 0,
            _ => GPU_MAX_DRAFT,
        })
    }
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        Self {
            banks: None,
            constrain: Mode::None,
            ablation: Ablation::Full,
            without_book: false,
            without_memory: false,
            threads: 2,
            max_plan_tokens: 128,
            max_draft: None,
            max_actions: None,
            max_task_tokens: 1024,
            bank_capacity: DEFAULT_BANK_CAPACITY,
            pending: 64,
            device: Backend::Cpu,
            device_dtype: candle_core::DType::F16,
            device_graphs: true,
            device_fused: true,
        }
    }
}

/// Where a plan's time went.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Latency {
    /// Grounding, the constraint automaton, the prompt's text and tokens.
    pub ground: Duration,
    /// The task's prompt rows through the model, and the plan marker's row of each branch.
    pub prefill: Duration,
    /// The working memory's write from the prompt rows and its quantization (Eq. 3-6).
    pub memory: Duration,
    /// R+ and R- from the banks (Eq. 10), handed to the branches.
    pub reconstruct: Duration,
    /// The plan's tokens.
    pub decode: Duration,
}

impl Latency {
    pub fn total(&self) -> Duration {
        self.ground + self.prefill + self.memory + self.reconstruct + self.decode
    }
}

/// A plan and what it took.
#[derive(Debug, Clone)]
pub struct PlanOutcome {
    /// The plan's non-empty lines, as generated.
    pub actions: Vec<String>,
    /// The generated text (the end token excluded).
    pub text: String,
    /// The plan run on the task from its initial state, up to its first unreadable line.
    pub validation: Validation,
    pub latency: Latency,
    /// Prompt tokens (the cached domain prefix included) and plan tokens.
    pub tokens_in: usize,
    pub tokens_out: usize,
    /// Of `tokens_out`, the tokens the constraint forced (no choice made), and those a
    /// draft had guessed.
    pub forced: usize,
    pub drafted: usize,
    /// Decoding passes of the branches (after the plan marker's).
    pub passes: usize,
    /// Composite procedures of R replaced by an entry of M+, and of M-.
    pub matched: (usize, usize),
    /// Branches decoded: 2 for contrastive planning, 1 for the one-branch ablations and
    /// whenever the branches' procedures were equal (then CP is greedy decoding).
    pub branches: usize,
    pub end: End,
}

impl PlanOutcome {
    /// The paper's success: every line is an action that executes and the goal holds.
    pub fn success(&self) -> bool {
        self.validation.valid() && self.validation.steps == self.actions.len()
    }
}

impl std::fmt::Display for PlanOutcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for a in &self.actions {
            writeln!(f, "{a}")?;
        }
        writeln!(f, "; {}", self.validation.to_string().replace('\n', "\n; "))?;
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        let l = &self.latency;
        writeln!(
            f,
            "; tokens: {} in, {} out ({} forced, {} drafted; {} passes); ended: {:?}; \
             procedures matched: {} in M+, {} in M-; branches decoded: {}",
            self.tokens_in,
            self.tokens_out,
            self.forced,
            self.drafted,
            self.passes,
            self.end,
            self.matched.0,
            self.matched.1,
            self.branches
        )?;
        write!(
            f,
            "; latency: ground {:.1} ms, prefill {:.1} ms, memory write {:.1} ms, bank \
             reconstruction {:.3} ms, decode {:.1} ms, total {:.1} ms",
            ms(l.ground),
            ms(l.prefill),
            ms(l.memory),
            ms(l.reconstruct),
            ms(l.decode),
            ms(l.total())
        )
    }
}

/// A trained domain, ready to prompt: its knowledge text and prefilled prefix.
struct KnownDomain {
    name: String,
    knowledge: String,
    prefix: Arc<Prefix>,
}

/// One bundle, loaded and warmed up, that plans and learns from feedback.
pub struct Runtime {
    opts: RuntimeOptions,
    tok: Tokenizer,
    model: Model,
    hook: Option<MemoryHook<Arc<MemoryWeights>>>,
    /// The memory-less baseline's adapter (a bundle of kind adapter: no memory, no banks).
    adapter: Option<AdapterHook<Arc<MemoryWeights>>>,
    domains: Vec<KnownDomain>,
    /// M+ and M- (none for an adapter bundle: it has no procedures).
    banks: Option<Banks>,
    pending: Pending,
    rec: Reconstruction,
    scratch: Scratch,
    /// The task's rows after the domain's prefix; the branches continue it without a copy
    /// ([`KvCache::share`]).
    prompt: KvCache,
    /// The prompt while the branches hold it; its buffers go back to `prompt` when the
    /// next plan starts.
    shared: Option<Arc<Prefix>>,
    /// Branch caches: each holds its plan's rows after the shared prompt.
    caches: Vec<KvCache>,
    /// One-branch decoding, and two-branch decoding by the ablation's rule.
    greedy: Decoder,
    contrastive: Decoder,
    stop: Stop,
    end: u32,
    /// The GPU path, when `opts.device` is one.
    gpu: Option<Gpu>,
}

/// The model on a GPU: one state of the ablation's branches (they take the prompt
/// together), and each domain's prefix there, in `Runtime::domains` order.
struct Gpu {
    model: DeviceModel,
    state: DeviceState,
    prefixes: Vec<Arc<DevicePrefix>>,
}

impl Drop for Runtime {
    /// The device goes while no other runtime of the process captures a graph: its cuBLAS
    /// handle synchronizes the device as it is destroyed (`device::outside_captures`).
    fn drop(&mut self) {
        if let Some(gpu) = self.gpu.take() {
            outside_captures(|| drop(gpu));
        }
    }
}

/// The bundle's fingerprint as bytes (bank files are tied to it).
fn fingerprint(bundle: &Bundle) -> Result<Fingerprint, RuntimeError> {
    let hex = &bundle.manifest.fingerprint;
    let bad = || RuntimeError::Fingerprint {
        bundle: bundle.dir.clone(),
        fingerprint: hex.clone(),
    };
    if hex.len() != 64 || !hex.is_ascii() {
        return Err(bad());
    }
    let mut out = [0u8; 32];
    for (o, pair) in out.iter_mut().zip(hex.as_bytes().chunks_exact(2)) {
        let s = std::str::from_utf8(pair).map_err(|_| bad())?;
        *o = u8::from_str_radix(s, 16).map_err(|_| bad())?;
    }
    Ok(out)
}

/// Runs `text` (one action per line) on `task`: the non-empty lines, and the validation of
/// the lines up to the first one that is not an action.
pub fn check_plan(task: &GroundTask, text: &str) -> (Vec<String>, Validation) {
    let actions: Vec<String> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(str::to_owned)
        .collect();
    let mut steps = Vec::with_capacity(actions.len());
    for (i, l) in actions.iter().enumerate() {
        let Some(mut s) = Step::parse(l) else { break };
        s.line = i + 1;
        steps.push(s);
    }
    let v = task.validate(&steps, "plan");
    (actions, v)
}

impl Runtime {
    /// Opens the bundle in `bundle_dir` (checking its base GGUF and fingerprint), loads the
    /// model, prefills the knowledge prefix of every domain the bundle was trained on, and
    /// opens the banks (the bank file of `opts.banks`, made for this bundle, or empty ones).
    pub fn open(bundle_dir: &Path, opts: RuntimeOptions) -> Result<Self, RuntimeError> {
        let branches = opts.ablation.branches().len();
        if opts.without_book && branches != 1 {
            return Err(RuntimeError::Options(
                "without the procedure-book both branches read the same M; use it with a \
                 one-branch ablation (without-cp)"
                    .into(),
            ));
        }
        if opts.without_memory && branches != 1 {
            return Err(RuntimeError::Options(
                "without memory both branches are the base model; use it with without-cp".into(),
            ));
        }
        if opts.max_plan_tokens == 0 || opts.max_task_tokens < 2 {
            return Err(RuntimeError::Options(
                "max_plan_tokens must be at least 1 and max_task_tokens at least 2".into(),
            ));
        }
        if opts.max_actions == Some(0) {
            return Err(RuntimeError::Options(
                "max_actions must be at least 1".into(),
            ));
        }
        let (bundle, gguf_path) = Bundle::open(bundle_dir, None)?;
        let adapter = bundle.manifest.memory.is_adapter();
        if adapter && (branches != 1 || opts.without_book || opts.banks.is_some()) {
            return Err(RuntimeError::Options(format!(
                "{} is an adapter bundle (the memory-less baseline): it has no working \
                 memory, procedures or banks, so contrastive planning, the bank file and \
                 without-book do not apply; plan greedily with the without-cp ablation",
                bundle.dir.display()
            )));
        }
        let gguf = GgufFile::open(&gguf_path)?;
        let tok = Tokenizer::from_gguf(&gguf)?;
        let model = Model::load(&gguf, opts.threads)?;
        let end = tok.token_id(prompt::END).ok_or_else(|| {
            RuntimeError::Options(format!("the tokenizer has no {}", prompt::END))
        })?;
        let cfg: TrainConfig = toml::from_str(&bundle.manifest.training.config).map_err(|e| {
            RuntimeError::Domains {
                bundle: bundle.dir.clone(),
                source: TrainError::Data(format!("the manifest's training config: {e}")),
            }
        })?;
        // The banks first: a bank file of another bundle is refused before the warm-up.
        let mc = bundle.manifest.memory.clone();
        let shape = Shape {
            units: mc.units,
            unit_dim: mc.unit_dim,
            chunks: mc.chunks(),
            slots: mc.slots,
            layers: mc.layers.len(),
            capacity_plus: opts.bank_capacity,
            capacity_minus: opts.bank_capacity,
        };
        let threshold = crate::bank::DEFAULT_THRESHOLD;
        let banks = if adapter {
            None
        } else {
            let gram = Gram::from_book(&bundle.weights.book_f32(), mc.units, mc.unit_dim)?;
            Some(match &opts.banks {
                Some(path) => Banks::open(path, &fingerprint(&bundle)?, shape, gram, threshold)?,
                None => Banks::in_memory(shape, gram, threshold)?,
            })
        };
        let mut domains = Vec::with_capacity(cfg.domains.len());
        for d in &cfg.domains {
            let pd = train::prepare_domain(&model, &tok, &d.domain).map_err(|source| {
                RuntimeError::Domains {
                    bundle: bundle.dir.clone(),
                    source,
                }
            })?;
            domains.push(KnownDomain {
                name: pd.domain.name.clone(),
                knowledge: prompt::domain_part(&pd.domain),
                prefix: pd.prefix,
            });
        }
        let longest = domains.iter().map(|d| d.prefix.len()).max().unwrap_or(0);
        let context = longest + opts.max_task_tokens + opts.max_plan_tokens + 1;
        if context > model.config().context_length {
            return Err(RuntimeError::Options(format!(
                "a prompt of {longest} + {} tokens and a plan of {} exceed the model's \
                 context of {}",
                opts.max_task_tokens,
                opts.max_plan_tokens,
                model.config().context_length
            )));
        }
        let weights = Arc::new(bundle.weights);
        let hook = (!opts.without_memory && !adapter).then(|| {
            let mut h = MemoryHook::new(weights.clone(), branches, opts.max_task_tokens);
            h.without_book(opts.without_book);
            h
        });
        let adapter = (!opts.without_memory && adapter)
            .then(|| AdapterHook::new(weights.clone()))
            .transpose()?;
        let mut greedy = Decoder::new(Rule::Greedy, tok.vocab_size(), opts.max_plan_tokens);
        let mut contrastive =
            Decoder::new(opts.ablation.rule(), tok.vocab_size(), opts.max_plan_tokens);
        if let Some(n) = opts.max_actions {
            let ends_line = (0..tok.vocab_size() as u32)
                .map(|t| tok.decode(&[t]).map(|s| s.contains('\n')))
                .collect::<Result<Box<[bool]>, _>>()?;
            greedy.stop_after_actions(ends_line.clone(), n);
            contrastive.stop_after_actions(ends_line, n);
        }
        for d in [&mut greedy, &mut contrastive] {
            d.drafting(opts.draft(), longest + opts.max_task_tokens);
        }
        // The prompt cache holds the task's rows after the domain's prefix, which every
        // branch then continues (one copy of the prompt however many branches); each branch
        // cache holds the plan marker and its plan.
        let prompt = KvCache::new(model.config(), opts.max_task_tokens);
        let caches = (0..branches)
            .map(|_| KvCache::new(model.config(), opts.max_plan_tokens + 1))
            .collect();
        let stop = Stop {
            max_tokens: opts.max_plan_tokens,
            tokens: tok.control_tokens().to_vec(),
        };
        let gpu = match opts.device {
            Backend::Cpu => None,
            b => {
                let memory = (!opts.without_memory).then_some(weights.as_ref());
                let device = b.device()?;
                let opened = (|| -> Result<Gpu, DeviceError> {
                    let model =
                        DeviceModel::load(&gguf, memory, &device, opts.device_dtype, context)?;
                    let mut state = model.state(branches, context, opts.max_task_tokens)?;
                    state.set_without_book(opts.without_book);
                    state.set_graphs(opts.device_graphs && model.device().is_cuda());
                    state.set_fused(opts.device_fused);
                    let prefixes: Vec<_> = domains
                        .iter()
                        .map(|d| model.prefix(d.prefix.tokens(), branches))
                        .collect::<Result<_, _>>()?;
                    // The passes' graphs are captured here, not in the first plan.
                    if let Some(p) = prefixes.first() {
                        state.warm_up(&model, p, opts.draft() + 1)?;
                    }
                    Ok(Gpu {
                        model,
                        state,
                        prefixes,
                    })
                })();
                // On a failure `device` is the device's last value: it goes while no other
                // runtime of the process captures, as in `Runtime`'s drop.
                match opened {
                    Ok(gpu) => Some(gpu),
                    Err(e) => {
                        outside_captures(move || {
                            let _last = device;
                        });
                        return Err(e.into());
                    }
                }
            }
        };
        Ok(Self {
            gpu,
            scratch: model.scratch_tail(PREFILL_CHUNK, branches, opts.draft() + 1),
            pending: Pending::new(&shape, opts.pending),
            rec: Reconstruction::new(&shape),
            tok,
            model,
            hook,
            adapter,
            domains,
            banks,
            prompt,
            shared: None,
            caches,
            greedy,
            contrastive,
            stop,
            end,
            opts,
        })
    }

    /// The options the runtime was opened with.
    pub fn options(&self) -> &RuntimeOptions {
        &self.opts
    }

    /// Whether [`Runtime::feedback`] has banks to learn into: a memory bundle opened with
    /// its memory (not `without_memory`, not an adapter bundle).
    pub fn learns(&self) -> bool {
        self.hook.is_some() && self.banks.is_some()
    }

    /// The banks (to inspect their entries); none for an adapter bundle.
    pub fn banks(&self) -> Option<&Banks> {
        self.banks.as_ref()
    }

    /// The tokenizer of the bundle's base model.
    pub fn tokenizer(&self) -> &Tokenizer {
        &self.tok
    }

    /// A plan for `problem` of `domain` (one the bundle was trained on), in one inference;
    /// its procedures wait under `task_id` for [`Runtime::feedback`].
    pub fn plan(
        &mut self,
        task_id: TaskId,
        domain: &Domain,
        problem: &Problem,
    ) -> Result<PlanOutcome, RuntimeError> {
        let t0 = Instant::now();
        let knowledge = prompt::domain_part(domain);
        let di = self.domains.iter().position(|d| d.knowledge == knowledge);
        let known = di
            .map(|i| &self.domains[i])
            .ok_or_else(|| RuntimeError::UnknownDomain {
                name: domain.name.clone(),
                known: self
                    .domains
                    .iter()
                    .map(|d| d.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            })?;
        let task = GroundTask::new(domain, problem).map_err(|source| RuntimeError::Task {
            problem: problem.name.clone(),
            source,
        })?;
        let mode = self.opts.constrain;
        let automaton = match mode {
            Mode::None => None,
            _ => Some(Automaton::new(&task, &self.tok, self.end)?),
        };
        let mut constraint = automaton.as_ref().map(|a| Constraint::new(a, &task, mode));
        let tokens = self
            .tok
            .encode(&prompt::task_part(domain, problem, &View::default()))?;
        if tokens.len() > self.opts.max_task_tokens || tokens.len() < 2 {
            return Err(RuntimeError::TaskTooLong {
                problem: problem.name.clone(),
                tokens: tokens.len(),
                max: self.opts.max_task_tokens,
            });
        }
        let t1 = Instant::now();
        if self.gpu.is_some() {
            let di = di.unwrap_or(0);
            return self.plan_on_device(task_id, di, &task, &tokens, constraint.as_mut(), [t0, t1]);
        }

        // The task's rows once, after the domain's cached prefix; they write M. The last
        // plan's branches let go of its prompt first, whose buffers come back.
        let (body, marker) = tokens.split_at(tokens.len() - 1);
        let w0 = known.prefix.len();
        for c in &mut self.caches {
            c.reset(None);
        }
        if let Some(p) = self.shared.take()
            && self.prompt.reclaim(p).is_err()
        {
            // Unreachable (nothing else holds the prompt), but then new buffers will do.
            self.prompt = KvCache::new(self.model.config(), self.opts.max_task_tokens);
        }
        self.prompt.reset(Some(known.prefix.clone()));
        let mut none = ();
        let hook: &mut dyn BlockHook = match (self.hook.as_mut(), self.adapter.as_mut()) {
            (Some(h), _) => {
                h.begin(w0, w0 + body.len())?;
                h
            }
            (None, Some(a)) => {
                a.begin(w0 + body.len());
                a
            }
            (None, None) => &mut none,
        };
        prefill(&self.model, &mut self.scratch, &mut self.prompt, body, hook)?;
        let t_body = Instant::now();
        if let Some(h) = self.hook.as_mut() {
            h.write()?;
        }
        let t2 = Instant::now();

        // R+ and R- from the banks (Eq. 10). Branches whose procedures are equal would give
        // equal logits, and contrastive planning over equal logits is greedy decoding
        // (decode::choose breaks ties by p+): then one branch runs.
        let ablation = self.opts.ablation.branches();
        let (matched, branches) = match (self.hook.as_mut(), self.banks.as_mut()) {
            (Some(h), Some(banks)) => {
                banks.reconstruct(h.codes(), &mut self.rec)?;
                let procedure = |p: Procedure| match p {
                    Procedure::Composed => None,
                    Procedure::Plus => Some(Polarity::Plus),
                    Procedure::Minus => Some(Polarity::Minus),
                };
                let codes = |p: Option<Polarity>| p.map_or(h.codes(), |p| self.rec.procedure(p));
                let distinct = ablation
                    .windows(2)
                    .any(|w| codes(procedure(w[0])) != codes(procedure(w[1])));
                let branches = if distinct { ablation.len() } else { 1 };
                for (seq, &p) in ablation[..branches].iter().enumerate() {
                    if let Some(p) = procedure(p) {
                        let r = self.rec.procedure(p);
                        h.set_procedure(seq, r)?;
                    }
                }
                let matched = (
                    self.rec.matched_count(Polarity::Plus),
                    self.rec.matched_count(Polarity::Minus),
                );
                (matched, branches)
            }
            _ => ((0, 0), 1),
        };
        let t3 = Instant::now();
        let shared = self.prompt.share();
        for c in &mut self.caches[..branches] {
            c.reset(Some(shared.clone()));
        }
        self.shared = Some(shared);

        // The plan marker once per branch, one batch: the first plan logits of each.
        let rows: Vec<Row> = (0..branches)
            .map(|seq| Row {
                seq,
                token: marker[0],
            })
            .collect();
        let mut none = ();
        let hook: &mut dyn BlockHook = match (self.hook.as_mut(), self.adapter.as_mut()) {
            (Some(h), _) => h,
            (None, Some(a)) => a,
            (None, None) => &mut none,
        };
        let mut refs: Vec<&mut KvCache> = self.caches[..branches].iter_mut().collect();
        self.model
            .forward(&mut self.scratch, &rows, &mut refs, hook, true)?;
        let t4 = Instant::now();
        let decoder = if branches > 1 {
            &mut self.contrastive
        } else {
            &mut self.greedy
        };
        let d = decoder.run(
            &self.model,
            &mut self.scratch,
            &mut refs,
            hook,
            constraint.as_mut(),
            &self.stop,
            &[known.prefix.tokens(), &tokens],
        )?;
        let t5 = Instant::now();
        if let Some(h) = self.hook.as_ref() {
            h.check()?;
            self.pending.remember(task_id, &self.rec);
        }
        let text = self.tok.decode(&d.tokens)?;
        let (actions, validation) = check_plan(&task, &text);
        Ok(PlanOutcome {
            actions,
            text,
            validation,
            latency: Latency {
                ground: t1 - t0,
                prefill: (t_body - t1) + (t4 - t3),
                memory: t2 - t_body,
                reconstruct: t3 - t2,
                decode: t5 - t4,
            },
            tokens_in: w0 + tokens.len(),
            tokens_out: d.tokens.len(),
            forced: d.forced,
            drafted: d.drafted,
            passes: d.forwards,
            matched,
            branches,
            end: d.stop,
        })
    }

    /// [`Runtime::plan`] on the GPU path, from the task's prompt tokens on: the branches
    /// take the prompt together (so both run even when R+ = R-: CP over equal logits is
    /// greedy decoding, and a second row costs little on a GPU).
    fn plan_on_device(
        &mut self,
        task_id: TaskId,
        di: usize,
        task: &GroundTask,
        tokens: &[u32],
        constraint: Option<&mut Constraint>,
        [t0, t1]: [Instant; 2],
    ) -> Result<PlanOutcome, RuntimeError> {
        let Some(g) = self.gpu.as_mut() else {
            return Err(RuntimeError::Options("no GPU path".into()));
        };
        g.state.reset(Some(&g.prefixes[di]))?;
        g.state.read_prompt(&g.model, tokens)?;
        let t_body = Instant::now();
        g.state.write_memory(&g.model)?;
        let t2 = Instant::now();
        let ablation = self.opts.ablation.branches();
        let codes = g.state.procedure().map(<[u8]>::to_vec);
        let matched = match (&codes, self.banks.as_mut()) {
            (Some(codes), Some(banks)) => {
                banks.reconstruct(codes, &mut self.rec)?;
                for (seq, &p) in ablation.iter().enumerate() {
                    let polarity = match p {
                        Procedure::Composed => continue,
                        Procedure::Plus => Polarity::Plus,
                        Procedure::Minus => Polarity::Minus,
                    };
                    g.state
                        .set_procedure(&g.model, seq, self.rec.procedure(polarity))?;
                }
                (
                    self.rec.matched_count(Polarity::Plus),
                    self.rec.matched_count(Polarity::Minus),
                )
            }
            _ => (0, 0),
        };
        let t3 = Instant::now();
        let marker = tokens[tokens.len() - 1];
        g.state.start(&g.model, marker)?;
        let t4 = Instant::now();
        let branches = g.state.batch();
        let decoder = if branches > 1 {
            &mut self.contrastive
        } else {
            &mut self.greedy
        };
        let d = decoder.run_on(
            &mut DeviceBranches {
                model: &g.model,
                state: &mut g.state,
            },
            constraint,
            &self.stop,
            &[g.prefixes[di].tokens(), tokens],
        )?;
        let t5 = Instant::now();
        if codes.is_some() {
            self.pending.remember(task_id, &self.rec);
        }
        let text = self.tok.decode(&d.tokens)?;
        let (actions, validation) = check_plan(task, &text);
        Ok(PlanOutcome {
            actions,
            text,
            validation,
            latency: Latency {
                ground: t1 - t0,
                prefill: (t_body - t1) + (t4 - t3),
                memory: t2 - t_body,
                reconstruct: t3 - t2,
                decode: t5 - t4,
            },
            tokens_in: g.prefixes[di].tokens().len() + tokens.len(),
            tokens_out: d.tokens.len(),
            forced: d.forced,
            drafted: d.drafted,
            passes: d.forwards,
            matched,
            branches,
            end: d.stop,
        })
    }

    /// The environment's verdict on task `task_id`'s plan (Algorithm 2): its R+ joins M+ on
    /// success, its R- joins M- on failure. Durable in the bank file when this returns Ok.
    pub fn feedback(
        &mut self,
        task_id: TaskId,
        success: bool,
    ) -> Result<FeedbackReport, RuntimeError> {
        let Some(banks) = self.banks.as_mut().filter(|_| self.hook.is_some()) else {
            return Err(RuntimeError::Options(
                "feedback needs the bundle's memory (R+ and R-); this runtime was opened \
                 without_memory or on an adapter bundle"
                    .into(),
            ));
        };
        let rec = self
            .pending
            .take(task_id)
            .ok_or(RuntimeError::UnknownTask {
                task: task_id,
                capacity: self.opts.pending.max(1),
            })?;
        let outcome = if success {
            Outcome::Success
        } else {
            Outcome::Failure
        };
        Ok(banks.feedback(outcome, rec)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_runtime_can_move_to_another_thread() {
        // The daemon owns the runtime on its own thread.
        fn send<T: Send>() {}
        send::<Runtime>();
    }

    #[test]
    fn plans_are_read_up_to_their_first_unreadable_line() {
        let d = Domain::parse(
            "(define (domain d) (:predicates (at ?x) (link ?x ?y))
              (:action go :parameters (?x ?y) :precondition (and (at ?x) (link ?x ?y))
                :effect (and (at ?y) (not (at ?x)))))",
            "d",
        )
        .unwrap();
        let p = Problem::parse(
            "(define (problem p) (:domain d) (:objects a b c)
              (:init (at a) (link a b) (link b c)) (:goal (and (at c))))",
            "p",
            &d,
        )
        .unwrap();
        let t = GroundTask::new(&d, &p).unwrap();
        let (actions, v) = check_plan(&t, "go a b\n\n  go b c  \n");
        assert_eq!(actions, ["go a b", "go b c"]);
        assert!(v.valid() && v.steps == 2);
        // A line that is no action ends the run there; an unknown action fails there.
        let (actions, v) = check_plan(&t, "go a b\ngo(b\ngo b c");
        assert_eq!(actions.len(), 3);
        assert_eq!((v.steps, v.applied, v.goal_reached), (1, 1, false));
        let (_, v) = check_plan(&t, "go a b\nwhat now\ngo b c");
        assert_eq!((v.steps, v.applied), (3, 1));
        assert!(v.failure.is_some());
    }
}
