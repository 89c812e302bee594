//! The agents an evaluation drives, behind one trait: NeSyPr's runtime (one LM inference
//! per plan, adapting through binary feedback) and the symbolic planner (the baseline of
//! the paper's "Comparison with symbolic planner"). Both see the same observed problem
//! and are judged the same way by the drivers (`drive`).

use std::time::{Duration, Instant};

use super::EvalError;
use crate::pddl::{Domain, GroundTask, Problem};
use crate::planner::{self, Status};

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
