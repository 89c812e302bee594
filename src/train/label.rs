//! The teacher π_tool for training data: a breadth-first search on a grounded task, which
//! gives a shortest plan. It stands in until the planner module (`planner/`, GBFS/A*)
//! lands on this branch; PDDLGym's problems need fewer than 10^5 states.

use std::collections::HashMap;
use std::collections::VecDeque;

use crate::pddl::{GroundTask, State};

/// A shortest plan (operator indices) of `task`, or `None` if there is none within
/// `max_states` expanded states.
pub fn shortest_plan(task: &GroundTask, max_states: usize) -> Option<Vec<usize>> {
    if task.is_goal(&task.init) {
        return Some(Vec::new());
    }
    // state → (parent state, operator)
    let mut seen: HashMap<State, Option<(State, usize)>> = HashMap::new();
    seen.insert(task.init.clone(), None);
    let mut queue = VecDeque::from([task.init.clone()]);
    let mut next = task.init.clone();
    while let Some(s) = queue.pop_front() {
        if seen.len() > max_states {
            return None;
        }
        for op in task.applicable(&s) {
            task.operators[op].apply_into(&s, &mut next);
            if seen.contains_key(&next) {
                continue;
            }
            seen.insert(next.clone(), Some((s.clone(), op)));
            if task.is_goal(&next) {
                let mut plan = vec![op];
                let mut at = s.clone();
                while let Some(Some((parent, op))) = seen.get(&at) {
                    plan.push(*op);
                    at = parent.clone();
                }
                plan.reverse();
                return Some(plan);
            }
            queue.push_back(next.clone());
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pddl::{Domain, Problem};

    #[test]
    fn finds_a_shortest_plan() {
        let d = Domain::parse(
            "(define (domain d) (:predicates (at ?x) (link ?x ?y))
              (:action go :parameters (?x ?y) :precondition (and (at ?x) (link ?x ?y))
                :effect (and (at ?y) (not (at ?x)))))",
            "d",
        )
        .unwrap();
        // a → b → c → d and a shortcut a → c.
        let p = Problem::parse(
            "(define (problem p) (:domain d) (:objects a b c d)
              (:init (at a) (link a b) (link b c) (link c d) (link a c)) (:goal (at d)))",
            "p",
            &d,
        )
        .unwrap();
        let t = GroundTask::new(&d, &p).unwrap();
        let plan = shortest_plan(&t, 1000).unwrap();
        let names: Vec<String> = plan.iter().map(|&o| t.operator_name(o)).collect();
        assert_eq!(names, ["(go a c)", "(go c d)"]);
        let v = t.validate(
            &crate::pddl::parse_plan(&names.join("\n"), "plan").unwrap(),
            "plan",
        );
        assert!(v.valid());
    }
}
