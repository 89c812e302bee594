//! The teacher π_tool for training data: the symbolic planner (`crate::planner`). The
//! paper trains on planner plans; we ask for an optimal one (A* with LM-cut) within a
//! state bound and fall back to the satisficing search (lazy GBFS, h_FF) when A* hits the
//! bound, so that a hard problem still gives a plan instead of being dropped.

use std::time::Duration;

use crate::pddl::GroundTask;
use crate::planner::{self, Config, Status};

/// A teacher plan: operator indices of the task, and whether it is optimal.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Label {
    pub ops: Vec<usize>,
    pub optimal: bool,
}

/// A plan of `task`: optimal if A*/LM-cut finds one within `max_states` states, else the
/// satisficing search's (same bound); `None` if the task is unsolvable or neither search
/// finds a plan within the bound.
pub fn label(task: &GroundTask, max_states: usize) -> Option<Label> {
    let run = |mut cfg: Config| {
        cfg.max_states = max_states;
        // A label is worth at most a minute: the bound, not the clock, is the rule.
        cfg.timeout = Some(Duration::from_secs(60));
        // Both configurations are valid, so `search` cannot refuse them.
        planner::search(task, &cfg).ok()
    };
    let opt = run(Config::optimal())?;
    let r = match opt.status {
        Status::Solved => opt,
        Status::Unsolvable => return None,
        Status::MemoryLimit | Status::Timeout => run(Config::satisficing())?,
    };
    (r.status == Status::Solved).then(|| Label {
        ops: r.plan.iter().map(|&o| o as usize).collect(),
        optimal: r.optimal,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pddl::{Domain, Problem};

    const DOMAIN: &str = "(define (domain d) (:predicates (at ?x) (link ?x ?y))
        (:action go :parameters (?x ?y) :precondition (and (at ?x) (link ?x ?y))
          :effect (and (at ?y) (not (at ?x)))))";

    fn task(init: &str, goal: &str) -> GroundTask {
        let d = Domain::parse(DOMAIN, "d").unwrap();
        let p = Problem::parse(
            &format!(
                "(define (problem p) (:domain d) (:objects a b c d e)
                  (:init {init}) (:goal {goal}))"
            ),
            "p",
            &d,
        )
        .unwrap();
        GroundTask::new(&d, &p).unwrap()
    }

    #[test]
    fn an_optimal_plan_when_a_star_fits_the_bound() {
        // a → b → c → d and a shortcut a → c.
        let t = task(
            "(at a) (link a b) (link b c) (link c d) (link a c)",
            "(at d)",
        );
        let l = label(&t, 1000).unwrap();
        assert!(l.optimal);
        let names: Vec<String> = l.ops.iter().map(|&o| t.operator_name(o)).collect();
        assert_eq!(names, ["(go a c)", "(go c d)"]);
        let plan = crate::pddl::parse_plan(&names.join("\n"), "plan").unwrap();
        assert!(t.validate(&plan, "plan").valid());
    }

    #[test]
    fn unsolvable_tasks_have_no_label() {
        let t = task("(at a) (link a b) (link c d)", "(at d)");
        assert_eq!(label(&t, 1000), None);
    }
}
