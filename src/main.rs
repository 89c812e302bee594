//! The `nesypr` command line: parses arguments and wires the library's parts, nothing more.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};
use nesypr::model::generate::complete;
use nesypr::model::gguf::{GgufFile, Summary};
use nesypr::model::llama::Model;
use nesypr::model::tokenizer::Tokenizer;
use nesypr::planner;
use nesypr::{eval, ipc, pddl, runtime, train};

#[derive(Parser)]
#[command(
    version,
    about = "NeSyPr runtime: whole robot plans in one LM inference"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// `nesypr eval`'s arguments (also the format of each line of a `--batch` file).
#[derive(clap::Args)]
struct EvalArgs {
    /// minecraft, rearrangement, glibrearrangement, virtualhome-behavior or
    /// virtualhome-environment.
    #[arg(long, required_unless_present_any = ["refresh_cache", "refresh_split", "summary", "batch"])]
    suite: Option<String>,
    /// The agent: full (NeSyPr), plus-only, minus-only, without-cp, follow-plus,
    /// follow-minus, without-book, base (no memory module), planner, planner-optimal or
    /// fast-downward (lama-first; NESYPR_FD names its fast-downward.py).
    #[arg(long, default_value = "full")]
    config: String,
    /// The runtime's decoding constraint: none, grammar or applicable.
    #[arg(long, default_value = "none")]
    constrain: String,
    /// The bundle folder (default: models/ and the suite's domain).
    #[arg(long)]
    bundle: Option<PathBuf>,
    /// Tokens a plan may have.
    #[arg(long, default_value_t = 128)]
    max_tokens: usize,
    /// Tokens a task's part of the prompt may have (objects, observation, goal); VirtualHome's
    /// tasks need up to ~3000, PDDLGym's fit the default.
    #[arg(long, default_value_t = 1024)]
    max_task_tokens: usize,
    /// CPU threads of each runtime.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Where the model runs: cpu (our kernels) or cuda[:N] (a build with --features cuda;
    /// docs/device.md).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// The GPU path's weight type: f16, bf16 or f32.
    #[arg(long, default_value = "f16")]
    dtype: String,
    /// Draft tokens checked per decoding pass (docs/decode.md); default: none on the CPU,
    /// 6 on a GPU.
    #[arg(long)]
    draft: Option<usize>,
    /// Orders (seeds 0..N) per task set (default: the paper's, 9 or 4).
    #[arg(long)]
    seeds: Option<usize>,
    /// Task sets, comma-separated (default: all of the suite's).
    #[arg(long, value_delimiter = ',')]
    sets: Vec<String>,
    /// The first N tasks of each order only.
    #[arg(long)]
    limit: Option<usize>,
    /// Fraction of the observation's facts removed (seeded), open loop.
    #[arg(long, default_value_t = 0.0)]
    drop: f64,
    /// Phases of the CSR curve and the continual analysis.
    #[arg(long, default_value_t = 15)]
    phases: usize,
    /// Re-evaluate the tasks met so far after every phase (FWT, BWT, FR, RR).
    #[arg(long)]
    continual: bool,
    /// Closed-loop step budget.
    #[arg(long, default_value_t = 30)]
    step_budget: usize,
    /// The planner's time limit per plan, seconds.
    #[arg(long)]
    timeout: Option<f64>,
    #[arg(long, default_value = "eval/results")]
    out: PathBuf,
    /// Streams (task set × order) run at once, each on its own thread with its own agent.
    #[arg(long, default_value_t = 1)]
    parallel: usize,
    /// Seconds after which no stream starts (those in flight finish); each run is recorded
    /// with the streams that ran.
    #[arg(long)]
    deadline: Option<f64>,
    /// Seconds after which a stream still running is abandoned (not recorded).
    #[arg(long)]
    cutoff: Option<f64>,
    /// A file of runs, one `nesypr eval` argument line each (`#` comments), run as one
    /// pool of streams under this command's --parallel and --deadline.
    #[arg(long)]
    batch: Option<PathBuf>,
    /// Recompute eval/optimal.json (A*, LM-cut on every problem) and the VirtualHome
    /// split from it, then exit.
    #[arg(long)]
    refresh_cache: bool,
    /// Re-derive only the VirtualHome split from the committed eval/optimal.json, then
    /// exit.
    #[arg(long)]
    refresh_split: bool,
    /// Only rebuild eval/results/README.md and the plots from the recorded runs.
    #[arg(long)]
    summary: bool,
}

/// One line of a `--batch` file.
#[derive(Parser)]
#[command(no_binary_name = true)]
struct BatchLine {
    #[command(flatten)]
    args: EvalArgs,
}

#[derive(Subcommand)]
enum Command {
    /// Print the architecture, tokenizer and tensor types of a GGUF model file.
    Inspect {
        /// The .gguf file (default model: assets/smollm2/SmolLM2-135M-Instruct.Q4_1.gguf).
        file: PathBuf,
    },
    /// Greedy generation from a prompt on the mapped GGUF (the backbone alone).
    Generate {
        /// The .gguf file.
        #[arg(long)]
        model: PathBuf,
        /// The prompt text, used as given (special tokens such as <|im_start|> are recognized).
        #[arg(long)]
        prompt: String,
        /// Wrap the prompt in the model's chat turn (ChatML: user, then assistant).
        #[arg(long)]
        chat: bool,
        #[arg(long, default_value_t = 128)]
        max_tokens: usize,
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// Train a memory module and procedure-book on a domain's train problems into a
    /// bundle (models/NAME/ beside the config).
    Train {
        #[arg(long)]
        config: PathBuf,
        /// Bundle folder (default: beside the config, named after it).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Continue from the bundle folder's checkpoint/.
        #[arg(long)]
        resume: bool,
        /// Where the training graph runs: cpu, or cuda[:N] (a build with --features cuda),
        /// which also computes the features (no cache).
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Stop the optimization after this many seconds (the manifest records the steps
        /// done).
        #[arg(long)]
        time_limit: Option<f64>,
    },
    /// Greedy plans from a bundle on a split, scored with the validator (CSR, CGC, Exe).
    Score {
        /// The bundle folder.
        #[arg(long)]
        bundle: PathBuf,
        /// `test`, `train` or a named split of the training config (VirtualHome's `seen`,
        /// `unseen`).
        #[arg(long, default_value = "test")]
        split: String,
        /// Score the base model alone, without the bundle's memory.
        #[arg(long)]
        no_memory: bool,
        /// At most this many problems per domain.
        #[arg(long)]
        limit: Option<usize>,
        #[arg(long, default_value_t = 128)]
        max_tokens: usize,
        /// Write the figures into the bundle's manifest.
        #[arg(long)]
        record: bool,
        /// Print every generated plan.
        #[arg(long)]
        verbose: bool,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Runtimes planning at once, each on --threads threads, taking the next problem
        /// as they finish (a many-core machine scores a split that many times faster; the
        /// figures do not depend on it).
        #[arg(long, default_value_t = 1)]
        parallel: usize,
        /// The decoding constraint: none, grammar or applicable.
        #[arg(long, default_value = "none")]
        constrain: String,
        /// Where the model runs: cpu or cuda[:N] (a build with --features cuda).
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Also write every problem's score and plan to this file as it comes, one JSON
        /// object a line (a run cut short keeps what it scored).
        #[arg(long)]
        jsonl: Option<PathBuf>,
        /// The --jsonl file holds an earlier run's lines (of this bundle, split and
        /// options): keep them, plan only the problems they lack, and append.
        #[arg(long, requires = "jsonl")]
        resume: bool,
        /// Tokens a task's part of the prompt may have.
        #[arg(long, default_value_t = 1024)]
        max_task_tokens: usize,
    },
    /// Continual evaluation on a suite (the paper's experiments): seeded orders, binary
    /// feedback only; writes eval/results/SUITE/CONFIG.{json,md} and rebuilds the summary
    /// (eval/results/README.md) with the paper's numbers and the CSR plots.
    Eval(EvalArgs),
    /// A whole plan for a task in one inference, with contrastive planning against the
    /// procedure banks; prints the plan, its validation and the latency split.
    Plan {
        /// The bundle folder (e.g. models/minecraft).
        #[arg(long)]
        bundle: PathBuf,
        domain: PathBuf,
        problem: PathBuf,
        /// The bank file (created if missing; tied to the bundle). Default: banks in memory.
        #[arg(long)]
        banks: Option<PathBuf>,
        /// Decoding constraint: none, grammar or applicable.
        #[arg(long, default_value = "none")]
        constrain: String,
        /// full, plus-only, minus-only, without-cp, follow-plus or follow-minus. Default:
        /// full; without-cp for an adapter bundle (the memory-less baseline plans greedily).
        #[arg(long)]
        ablation: Option<String>,
        /// "w/o the procedure-book": the plan reads M in place of R (with without-cp).
        #[arg(long)]
        without_book: bool,
        #[arg(long, default_value_t = 128)]
        max_tokens: usize,
        /// Draft tokens checked per decoding pass (prompt lookup; the same plan in fewer
        /// passes); 0 turns drafts off. Default: none on the CPU, 6 on a GPU.
        #[arg(long)]
        draft: Option<usize>,
        /// Closed loop: stop after this many actions.
        #[arg(long)]
        max_actions: Option<usize>,
        /// Give the banks the validator's verdict as the task's feedback.
        #[arg(long)]
        feedback: bool,
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Where the model runs: cpu (our kernels) or cuda[:N] (a build with --features
        /// cuda; docs/device.md).
        #[arg(long, default_value = "cpu")]
        device: String,
    },
    /// The planning daemon: serves plans and takes feedback over iceoryx2 shared memory
    /// (docs/ipc.md) until SIGTERM or SIGINT.
    Serve {
        /// The daemon's config file (example: tools/systemd/serve.toml).
        #[arg(long)]
        config: PathBuf,
    },
    /// A stand-in perception process: sends PDDL problem files to a running daemon and
    /// prints the plans; with --feedback also the executor, reporting each plan's outcome in
    /// the simulator.
    Client {
        /// The daemon's instance name.
        #[arg(long, default_value = "nesypr")]
        instance: String,
        /// The domain file the problems are written for.
        #[arg(long)]
        domain: PathBuf,
        problems: Vec<PathBuf>,
        /// Run each plan in the PDDL simulator and send the verdict as feedback.
        #[arg(long)]
        feedback: bool,
        /// Seconds to wait for each answer.
        #[arg(long, default_value_t = 120.0)]
        timeout: f64,
    },
    /// Run a plan on a PDDL problem: the first failing step and precondition, the
    /// sub-goals met. Exits 0 only for a valid plan that reaches the goal.
    Validate {
        domain: PathBuf,
        problem: PathBuf,
        /// One action per line: `(move a b)`, `move(a:t, b:t)` or `move a b`.
        plan: PathBuf,
    },
    /// Find a plan by heuristic search; print it in Fast Downward's form, then the
    /// statistics as `;` comments. Exit codes: 0 solved, 11 proven unsolvable, 22 state
    /// bound reached, 23 timeout (Fast Downward's), 1 error.
    Solve {
        domain: PathBuf,
        problem: PathBuf,
        /// An optimal plan: A* with LM-cut (default: lazy GBFS, h_FF, preferred operators).
        #[arg(long)]
        optimal: bool,
        /// Search engine: lazy, gbfs (eager), wastar or astar (overrides --optimal's).
        #[arg(long)]
        search: Option<String>,
        /// The weight of wastar.
        #[arg(long, default_value_t = 5)]
        weight: u32,
        /// Heuristic: ff, lmcut, hmax or blind (overrides --optimal's).
        #[arg(long)]
        heuristic: Option<String>,
        /// Search time limit in seconds.
        #[arg(long)]
        timeout: Option<f64>,
        /// The most states the search may store (its memory bound).
        #[arg(long, default_value_t = planner::DEFAULT_MAX_STATES)]
        max_states: usize,
        /// Search every operator (no backward relevance pruning), to compare.
        #[arg(long)]
        keep_irrelevant: bool,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        // Colour codes only on a terminal: a journal or a log file gets plain text.
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", report(&e));
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Inspect { file } => {
            let gguf = GgufFile::open(&file)?;
            println!("{}", Summary::read(&gguf)?);
        }
        Command::Generate {
            model,
            prompt,
            chat,
            max_tokens,
            threads,
        } => {
            let gguf = GgufFile::open(&model)?;
            let tokenizer = Tokenizer::from_gguf(&gguf)?;
            let lm = Model::load(&gguf, threads)?;
            let text = if chat {
                format!("<|im_start|>user\n{prompt}<|im_end|>\n<|im_start|>assistant\n")
            } else {
                prompt
            };
            let c = complete(&lm, &tokenizer, &text, max_tokens)?;
            println!("{}", c.text);
            eprintln!(
                "{} prompt tokens in {:.3} s, {} generated in {:.3} s ({:?})",
                c.prompt_tokens,
                c.prefill.as_secs_f64(),
                c.generation.tokens.len(),
                c.decode.as_secs_f64(),
                c.generation.stop
            );
        }
        Command::Train {
            config,
            out,
            resume,
            device,
            time_limit,
        } => {
            let opts = train::RunOptions {
                out,
                resume,
                backend: device.parse()?,
                time_limit_s: time_limit,
            };
            let r = train::train(&config, &opts)?;
            let t = &r.manifest.training;
            println!(
                "{}: {} examples, {} steps in {:.0} s on {}; final ce {:.4}, vq {:.4}; {} of {} units used (perplexity {:.1}); fingerprint {}",
                r.out.display(),
                t.examples,
                t.steps,
                t.wall_s,
                t.machine,
                t.final_ce,
                t.final_vq,
                t.units_used,
                r.manifest.memory.units,
                t.unit_perplexity,
                r.manifest.fingerprint
            );
        }
        Command::Score {
            bundle: dir,
            split,
            no_memory,
            limit,
            max_tokens,
            record,
            verbose,
            threads,
            parallel,
            constrain,
            device,
            jsonl,
            resume,
            max_task_tokens,
        } => {
            let opts = runtime::RuntimeOptions {
                ablation: nesypr::decode::Ablation::WithoutCp,
                without_memory: no_memory,
                threads,
                max_plan_tokens: max_tokens,
                constrain: constrain.parse()?,
                device: device.parse()?,
                max_task_tokens,
                ..runtime::RuntimeOptions::default()
            };
            let done = match (&jsonl, resume) {
                (Some(path), true) => train::score::read_scores(path)?,
                _ => Vec::new(),
            };
            let mut lines = match &jsonl {
                Some(path) => Some(std::io::BufWriter::new(
                    std::fs::OpenOptions::new()
                        .create(true)
                        .write(true)
                        .append(resume)
                        .truncate(!resume)
                        .open(path)?,
                )),
                None => None,
            };
            println!("| split | problems | unsolvable left out | CSR % | CGC % | Exe % |");
            println!("| --- | --- | --- | --- | --- | --- |");
            let job = train::score::ScoreJob {
                split: &split,
                limit,
                opts,
                parallel,
                done: &done,
                record,
            };
            let rows = train::score::score_bundle(&dir, job, &mut |p| {
                if let Some(w) = lines.as_mut() {
                    use std::io::Write;
                    let line = serde_json::to_string(p).unwrap_or_default();
                    // A line that cannot be written is lost, not the run.
                    let _ = writeln!(w, "{line}").and_then(|()| w.flush());
                }
                if verbose {
                    eprintln!(
                        "{} {} ({}/{} executable):\n{}",
                        p.problem,
                        if p.success { "SOLVED" } else { "failed" },
                        p.executable,
                        p.steps,
                        p.plan
                    );
                }
            })?;
            for r in rows {
                let s = &r.score;
                println!(
                    "| {} | {} | {} | {:.1} | {:.1} | {:.1} |",
                    r.tag,
                    s.problems.len(),
                    s.unsolvable.len(),
                    s.csr(),
                    s.cgc(),
                    s.exe()
                );
            }
        }
        Command::Eval(args) => return run_eval(&args),
        Command::Plan {
            bundle,
            domain,
            problem,
            banks,
            constrain,
            ablation,
            without_book,
            max_tokens,
            draft,
            max_actions,
            feedback,
            threads,
            device,
        } => {
            let d = pddl::Domain::from_file(&domain)?;
            let p = pddl::Problem::from_file(&problem, &d)?;
            let ablation = match ablation {
                Some(a) => a.parse()?,
                None if nesypr::bundle::Manifest::read(&bundle)?.memory.is_adapter() => {
                    nesypr::decode::Ablation::WithoutCp
                }
                None => nesypr::decode::Ablation::Full,
            };
            let opts = runtime::RuntimeOptions {
                banks,
                constrain: constrain.parse()?,
                ablation,
                without_book,
                threads,
                max_plan_tokens: max_tokens,
                max_draft: draft,
                max_actions,
                device: device.parse()?,
                ..runtime::RuntimeOptions::default()
            };
            let opened = std::time::Instant::now();
            let mut rt = runtime::Runtime::open(&bundle, opts)?;
            eprintln!(
                "; {} opened, domain knowledge prefilled, in {:.2} s",
                bundle.display(),
                opened.elapsed().as_secs_f64()
            );
            let out = rt.plan(0, &d, &p)?;
            println!("{out}");
            if feedback {
                let r = rt.feedback(0, out.success())?;
                println!(
                    "feedback {}: {} procedures stored, {} already there, {} evicted (event {})",
                    if out.success() {
                        "success → M+"
                    } else {
                        "failure → M-"
                    },
                    r.stored,
                    r.duplicates,
                    r.evicted,
                    r.seq
                );
            }
        }
        Command::Serve { config } => {
            let cfg = ipc::DaemonConfig::read(&config)?;
            let c = cfg.clone();
            ipc::serve(&cfg, move || ipc::bundles::Bundles::open(&c))?;
        }
        Command::Client {
            instance,
            domain,
            problems,
            feedback,
            timeout,
        } => {
            let opts = ipc::perception::Options {
                instance,
                domain,
                problems,
                feedback,
                timeout: std::time::Duration::try_from_secs_f64(timeout)
                    .map_err(|e| anyhow::anyhow!("--timeout: {e}, expected seconds >= 0"))?,
            };
            let n = ipc::perception::run(&opts, &mut std::io::stdout().lock())?;
            eprintln!(
                "{} sent, {} planned, {} succeeded in the simulator, {} acknowledged",
                n.sent, n.planned, n.succeeded, n.acknowledged
            );
        }
        Command::Validate {
            domain,
            problem,
            plan,
        } => {
            let d = pddl::Domain::from_file(&domain)?;
            let p = pddl::Problem::from_file(&problem, &d)?;
            let task = pddl::GroundTask::new(&d, &p)?;
            let steps = pddl::read_plan(&plan)?;
            let v = task.validate(&steps, &plan.display().to_string());
            println!("{v}");
            if !v.valid() {
                return Ok(ExitCode::FAILURE);
            }
        }
        Command::Solve {
            domain,
            problem,
            optimal,
            search,
            weight,
            heuristic,
            timeout,
            max_states,
            keep_irrelevant,
        } => {
            let t0 = std::time::Instant::now();
            let d = pddl::Domain::from_file(&domain)?;
            let p = pddl::Problem::from_file(&problem, &d)?;
            let task = pddl::GroundTask::new(&d, &p)?;
            let translate = t0.elapsed();
            let mut cfg = if optimal {
                planner::Config::optimal()
            } else {
                planner::Config::satisficing()
            };
            if let Some(name) = search {
                cfg.engine = planner::Engine::parse(&name, weight)?;
                cfg.preferred &= cfg.engine != planner::Engine::Astar;
            }
            cfg.prune_irrelevant = !keep_irrelevant;
            if let Some(name) = heuristic {
                cfg.heuristic = name.parse()?;
                cfg.preferred &= cfg.heuristic == planner::HeuristicKind::Ff;
            }
            cfg.timeout = timeout
                .map(std::time::Duration::try_from_secs_f64)
                .transpose()
                .map_err(|e| anyhow::anyhow!("--timeout: {e}, expected seconds >= 0"))?;
            cfg.max_states = max_states;
            let r = planner::search(&task, &cfg)?;
            if r.status == planner::Status::Solved {
                print!("{}", planner::plan_text(&task, &r.plan));
            }
            println!(
                "; status: {}{}",
                r.status,
                if r.optimal { " (optimal)" } else { "" }
            );
            println!("{}", r.stats);
            println!(
                "; {} facts, {} operators; parse and ground {:.3} ms, total {:.3} ms",
                task.facts.len(),
                task.operators.len(),
                translate.as_secs_f64() * 1e3,
                t0.elapsed().as_secs_f64() * 1e3
            );
            return Ok(ExitCode::from(r.status.exit_code()));
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `nesypr eval`: one run, a batch of runs, or the caches and summary.
fn run_eval(a: &EvalArgs) -> Result<ExitCode> {
    if a.summary {
        eval::report::summary(&a.out)?;
        return Ok(ExitCode::SUCCESS);
    }
    if a.refresh_cache || a.refresh_split {
        eval::run::refresh_cache(a.refresh_cache)?;
        return Ok(ExitCode::SUCCESS);
    }
    let secs = |s: Option<f64>| s.map(std::time::Duration::try_from_secs_f64).transpose();
    let schedule = eval::run::Schedule {
        parallel: a.parallel,
        deadline: secs(a.deadline)?,
        cutoff: secs(a.cutoff)?,
    };
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let Some(file) = &a.batch else {
        let r = eval::run::run_parallel(&eval_options(a, command)?, schedule)?;
        println!("{}", eval::report::run_markdown(&r));
        return Ok(ExitCode::SUCCESS);
    };
    let text =
        std::fs::read_to_string(file).map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
    let mut runs = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let at = |e: &dyn std::fmt::Display| anyhow::anyhow!("{}:{}: {e}", file.display(), n + 1);
        let l = BatchLine::try_parse_from(line.split_whitespace()).map_err(|e| at(&e))?;
        let b = &l.args;
        if b.batch.is_some() || b.summary || b.refresh_cache || b.refresh_split {
            return Err(at(
                &"a batch line is one run (no --batch, --summary, --refresh-*)",
            ));
        }
        if b.parallel != 1 || b.deadline.is_some() || b.cutoff.is_some() {
            return Err(at(
                &"--parallel, --deadline and --cutoff belong to the batch's command",
            ));
        }
        runs.push(eval_options(&l.args, format!("{command} # {line}")).map_err(|e| at(&e))?);
    }
    let mut failed = false;
    for f in eval::run::run_batch(&runs, schedule)? {
        match f.result {
            Ok(Some(r)) => {
                let tasks: usize = r.sets.iter().map(|s| s.tasks * s.streams.len()).sum();
                println!("{}: {tasks} tasks, {:.0} s", f.name, r.meta.stream_s);
            }
            Ok(None) => println!("{}: not run (deadline)", f.name),
            Err(e) => {
                failed = true;
                println!("{}: error: {e}", f.name);
            }
        }
    }
    Ok(if failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}

/// The run `a` describes.
fn eval_options(a: &EvalArgs, command: String) -> Result<eval::EvalOptions> {
    let suite = a.suite.clone().unwrap_or_default();
    let args = eval::AgentArgs {
        config: a.config.clone(),
        constrain: a.constrain.clone(),
        bundle: a.bundle.clone(),
        timeout_s: a.timeout,
        threads: a.threads,
        max_plan_tokens: a.max_tokens,
        max_task_tokens: a.max_task_tokens,
        device: a.device.clone(),
        dtype: a.dtype.clone(),
        max_draft: a.draft,
    };
    Ok(eval::EvalOptions {
        agent: eval::AgentSpec::parse(&args, &suite)?,
        suite,
        orders: a.seeds,
        sets: a.sets.clone(),
        limit: a.limit,
        drop: a.drop,
        phases: a.phases,
        continual: a.continual,
        step_budget: a.step_budget,
        out: a.out.clone(),
        command,
    })
}

/// The error and its causes, each said once: a message that already ends with its cause's
/// text (a thiserror `{source}`) is not followed by it again.
fn report(e: &anyhow::Error) -> String {
    let mut text = e.to_string();
    for cause in e.chain().skip(1) {
        let cause = cause.to_string();
        if !text.ends_with(&cause) {
            text.push_str(": ");
            text.push_str(&cause);
        }
    }
    text
}
