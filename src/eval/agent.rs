//! The agents an evaluation drives, behind one trait: NeSyPr's runtime (one LM inference
//! per plan, adapting through binary feedback) and the symbolic planner (the baseline of
//! the paper's "Comparison with symbolic planner"). Both see the same observed problem
//! and are judged the same way by the drivers (`drive`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::EvalError;
use crate::pddl::{Domain, GroundTask, Problem};
use crate::planner::{self, Status};
use crate::runtime::{Runtime, RuntimeError, RuntimeOptions};

/// What an agent proposes for an observed task.
#[derive(Debug, Clone, Default)]
pub struct Proposal {
    /// Actions, one per entry, in any form `pddl::Step::parse` reads.
    pub actions: Vec<String>,
    /// Wall time the agent took, seconds.
    pub seconds: f64,
    pub tokens_in: usize,
    pub tokens_out: usize,
}

/// An agent solving a stream of tasks.
pub trait Agent {
    /// A plan for `problem` as observed (its `:init` may be incomplete). `task_id` ties a
    /// later `feedback` to this plan.
    fn plan(
        &mut self,
        task_id: u64,
        domain: &Domain,
        problem: &Problem,
    ) -> Result<Proposal, EvalError>;
    /// Binary task feedback (success or failure), the only signal the agent gets back.
    fn feedback(&mut self, task_id: u64, success: bool) -> Result<(), EvalError>;
    /// Forget what earlier streams taught, so that each stream starts alike.
    fn reset(&mut self) -> Result<(), EvalError>;
}

/// The symbolic planner as an agent: grounds the observed problem and searches it within
/// a time budget; learns nothing from feedback. Proposes no action when the search fails
/// (unsolvable as observed, time or state bound).
pub struct PlannerAgent {
    pub config: planner::Config,
    /// How the last search ended.
    pub last: Option<Status>,
}

impl PlannerAgent {
    pub fn new(config: planner::Config, timeout: Option<Duration>) -> Self {
        PlannerAgent {
            config: planner::Config { timeout, ..config },
            last: None,
        }
    }
}

impl Agent for PlannerAgent {
    fn plan(&mut self, _: u64, domain: &Domain, problem: &Problem) -> Result<Proposal, EvalError> {
        let t0 = Instant::now();
        let task = GroundTask::new(domain, problem).map_err(EvalError::pddl)?;
        let r =
            planner::search(&task, &self.config).map_err(|e| EvalError::Planner(e.to_string()))?;
        self.last = Some(r.status);
        let actions = match r.status {
            Status::Solved => r
                .plan
                .iter()
                .map(|&o| task.operator_name(o as usize))
                .collect(),
            _ => Vec::new(),
        };
        Ok(Proposal {
            actions,
            seconds: t0.elapsed().as_secs_f64(),
            ..Proposal::default()
        })
    }

    fn feedback(&mut self, _: u64, _: bool) -> Result<(), EvalError> {
        Ok(())
    }

    fn reset(&mut self) -> Result<(), EvalError> {
        Ok(())
    }
}

/// Fast Downward (lama-first) as an agent, a second symbolic baseline: writes the domain
/// and the observed problem to a scratch folder, runs `python3 FD --alias lama-first`
/// (`FD`: the `fast-downward.py` that `NESYPR_FD` names; bench/planner installs it from
/// PyPI's up-fast-downward) within the time budget, and proposes the plan it wrote, or
/// nothing when it found none (unsolvable as observed, out of time). Its time is the whole
/// process's, translator included.
pub struct FastDownwardAgent {
    script: PathBuf,
    timeout: Option<Duration>,
    scratch: PathBuf,
}

/// The environment variable naming Fast Downward's `fast-downward.py`.
pub const FD_ENV: &str = "NESYPR_FD";

impl FastDownwardAgent {
    pub fn new(timeout: Option<Duration>) -> Result<Self, EvalError> {
        let script = std::env::var_os(FD_ENV).map(PathBuf::from).ok_or_else(|| {
            EvalError::Agent(format!(
                "{FD_ENV} must name Fast Downward's fast-downward.py (bench/planner/run.sh \
                 installs it: bench/.venv-fd/lib/python3.*/site-packages/up_fast_downward/downward/)"
            ))
        })?;
        // One scratch folder per agent: streams run on several threads at once.
        static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let scratch = std::env::temp_dir().join(format!("nesypr-fd-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&scratch).map_err(|source| EvalError::Io {
            path: scratch.clone(),
            source,
        })?;
        Ok(FastDownwardAgent {
            script,
            timeout,
            scratch,
        })
    }

    fn io(&self, source: std::io::Error) -> EvalError {
        EvalError::Io {
            path: self.scratch.clone(),
            source,
        }
    }
}

impl Drop for FastDownwardAgent {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.scratch);
    }
}

impl Agent for FastDownwardAgent {
    fn plan(&mut self, _: u64, domain: &Domain, problem: &Problem) -> Result<Proposal, EvalError> {
        let t0 = Instant::now();
        let (d, p, plan) = (
            self.scratch.join("domain.pddl"),
            self.scratch.join("problem.pddl"),
            self.scratch.join("sas_plan"),
        );
        std::fs::write(&d, domain.to_string()).map_err(|e| self.io(e))?;
        std::fs::write(&p, problem.to_string()).map_err(|e| self.io(e))?;
        let _ = std::fs::remove_file(&plan);
        let mut child = std::process::Command::new("python3")
            .arg(&self.script)
            .arg("--plan-file")
            .arg(&plan)
            .args(["--alias", "lama-first"])
            .arg(&d)
            .arg(&p)
            .current_dir(&self.scratch)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .map_err(|e| EvalError::Planner(format!("python3 {}: {e}", self.script.display())))?;
        let solved = loop {
            if let Some(status) = child.try_wait().map_err(|e| self.io(e))? {
                break status.success();
            }
            if self.timeout.is_some_and(|t| t0.elapsed() >= t) {
                let _ = child.kill();
                let _ = child.wait();
                break false;
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        let actions = match solved {
            true => std::fs::read_to_string(&plan)
                .map_err(|e| self.io(e))?
                .lines()
                .map(|l| l.split(';').next().unwrap_or("").trim())
                .filter(|l| !l.is_empty())
                .map(String::from)
                .collect(),
            false => Vec::new(),
        };
        Ok(Proposal {
            actions,
            seconds: t0.elapsed().as_secs_f64(),
            ..Proposal::default()
        })
    }

    fn feedback(&mut self, _: u64, _: bool) -> Result<(), EvalError> {
        Ok(())
    }

    fn reset(&mut self) -> Result<(), EvalError> {
        Ok(())
    }
}

/// NeSyPr's runtime as an agent: one inference per plan over a bundle, the banks in
/// memory, binary feedback into M+ / M-; `reset` reopens the runtime with empty banks.
///
/// Feedback credits a task's first plan (from its initial observation): in the closed
/// loop the later steps' plans get fresh runtime ids that are never fed back, so one task
/// adds one entry per memory layer to M+ or M-, as in the open loop.
pub struct RuntimeAgent {
    bundle: PathBuf,
    opts: RuntimeOptions,
    rt: Runtime,
    /// Runtime ids handed out so far.
    next: u64,
    /// A task's first runtime id, until its feedback.
    first: HashMap<u64, u64>,
    /// Whether the runtime has planned since it was opened (a fresh one needs no reset).
    used: bool,
}

fn runtime_error(e: RuntimeError) -> EvalError {
    EvalError::Agent(e.to_string())
}

impl RuntimeAgent {
    pub fn open(bundle: &Path, opts: RuntimeOptions) -> Result<Self, EvalError> {
        let rt = Runtime::open(bundle, opts.clone()).map_err(runtime_error)?;
        Ok(RuntimeAgent {
            bundle: bundle.into(),
            opts,
            rt,
            next: 0,
            first: HashMap::new(),
            used: false,
        })
    }
}

impl Agent for RuntimeAgent {
    fn plan(
        &mut self,
        task_id: u64,
        domain: &Domain,
        problem: &Problem,
    ) -> Result<Proposal, EvalError> {
        self.next += 1;
        self.used = true;
        let id = self.next;
        self.first.entry(task_id).or_insert(id);
        let o = self.rt.plan(id, domain, problem).map_err(runtime_error)?;
        Ok(Proposal {
            actions: o.actions,
            seconds: o.latency.total().as_secs_f64(),
            tokens_in: o.tokens_in,
            tokens_out: o.tokens_out,
        })
    }

    fn feedback(&mut self, task_id: u64, success: bool) -> Result<(), EvalError> {
        match self.first.remove(&task_id) {
            // The base LM and the memory-less baseline learn nothing from feedback.
            Some(_) if !self.rt.learns() => Ok(()),
            Some(id) => self
                .rt
                .feedback(id, success)
                .map(|_| ())
                .map_err(runtime_error),
            None => Err(EvalError::Agent(format!(
                "feedback for task {task_id}, which was never planned"
            ))),
        }
    }

    fn reset(&mut self) -> Result<(), EvalError> {
        if self.used {
            self.rt = Runtime::open(&self.bundle, self.opts.clone()).map_err(runtime_error)?;
            self.used = false;
        }
        self.first.clear();
        Ok(())
    }
}
