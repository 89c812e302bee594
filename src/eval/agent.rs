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
        self.rt = Runtime::open(&self.bundle, self.opts.clone()).map_err(runtime_error)?;
        self.first.clear();
        Ok(())
    }
}
