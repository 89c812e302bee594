//! The symbolic planner: heuristic search on a `GroundTask` of `pddl/`. It labels the
//! training problems with plans (the teacher), gives the optimal plan lengths SPL needs,
//! and is the baseline (and fallback) the LM runtime is measured against.
//!
//! Small interchangeable pieces, one interface each: the delete relaxation (`relaxed`),
//! heuristics on it (`heuristic`: blind, h_max, h_FF with preferred operators, LM-cut),
//! the backward relevance analysis that prunes operators before a search (`relevance`),
//! the successor generator (`successors`), the state registry with its memory bound
//! (`registry`) and the best-first search engines with their statistics (`search`).
//! It reads the grounded task through `pddl`'s public API only.

pub mod error;
pub mod heuristic;
pub mod registry;
pub mod relaxed;
pub mod relevance;
pub mod search;
pub mod successors;

pub use error::PlannerError;
pub use heuristic::{Heuristic, HeuristicKind};
pub use search::{Config, DEFAULT_MAX_STATES, Engine, SearchResult, Stats, Status, search};

use std::fmt::Write as _;

use crate::pddl::GroundTask;

/// A plan in Fast Downward's `sas_plan` form: one `(name arg ...)` a line, then
/// `; cost = N (unit cost)` or `(general cost)`.
pub fn plan_text(task: &GroundTask, plan: &[u32]) -> String {
    let mut s = String::new();
    let mut cost = 0u64;
    for &op in plan {
        s.push_str(&task.operator_name(op as usize));
        s.push('\n');
        cost += task.operators[op as usize].cost as u64;
    }
    let unit = task.operators.iter().all(|o| o.cost == 1);
    let kind = if unit { "unit cost" } else { "general cost" };
    let _ = writeln!(s, "; cost = {cost} ({kind})");
    s
}
