//! The drivers: run one task with an agent and judge it on the true task.
//!
//! - Open loop: the agent sees the (possibly incomplete) observation once and emits a
//!   whole plan; the simulator runs it to its first failing action (`train::score::judge`,
//!   the same judge as `nesypr score`); only success or failure goes back.
//! - Closed loop: at each step the agent sees the current state as an observation and its
//!   first proposed action is executed; an inapplicable or unreadable action changes
//!   nothing and counts as not executable; the episode ends at the goal, when the agent
//!   proposes nothing, or after the step budget. Exe is then the share of emitted actions
//!   that executed, wherever they came in the episode.

use std::collections::HashSet;

use super::EvalError;
use super::agent::{Agent, Proposal};
use super::metrics::TaskRecord;
use crate::memory::weights::Rng;
use crate::pddl::ast::Fact;
use crate::pddl::{Domain, GroundTask, Problem, State, Step};
use crate::prompt;
use crate::train::score::{ProblemScore, judge};

/// One task of a stream.
pub struct Episode<'a> {
    pub id: u64,
    /// Asset-relative path, for the record.
    pub name: &'a str,
    pub domain: &'a Domain,
    pub problem: &'a Problem,
    /// The true task, grounded from `problem`.
    pub task: &'a GroundTask,
    pub optimal: Option<usize>,
    /// Give the agent its success or failure afterwards (off while re-evaluating).
    pub feedback: bool,
}

/// Runs an open-loop episode; `observed` is what the agent sees (the problem itself, or
/// one with facts removed, see [`drop_facts`]).
pub fn open_loop(
    agent: &mut dyn Agent,
    ep: &Episode<'_>,
    observed: &Problem,
    dropped: usize,
) -> Result<TaskRecord, EvalError> {
    let p = agent.plan(ep.id, ep.domain, observed)?;
    let text = p.actions.join("\n");
    let (success, goals_met, executable, steps) = judge(ep.task, &text);
    if ep.feedback {
        agent.feedback(ep.id, success)?;
    }
    Ok(record(
        ep, &p, success, goals_met, executable, steps, text, dropped,
    ))
}

/// Runs a closed-loop episode of at most `budget` steps.
pub fn closed_loop(
    agent: &mut dyn Agent,
    ep: &Episode<'_>,
    budget: usize,
) -> Result<TaskRecord, EvalError> {
    let task = ep.task;
    let fluent: HashSet<String> = (0..task.facts.len() as u32)
        .map(|f| task.fact_name(f))
        .collect();
    let mut state = task.init.clone();
    let mut next = state.clone();
    let mut total = Proposal::default();
    let (mut steps, mut executable) = (0, 0);
    let mut taken = Vec::new();
    for _ in 0..budget {
        if task.is_goal(&state) {
            break;
        }
        let obs = observed_state(ep.problem, task, &fluent, &state);
        let p = agent.plan(ep.id, ep.domain, &obs)?;
        total.seconds += p.seconds;
        total.tokens_in += p.tokens_in;
        total.tokens_out += p.tokens_out;
        let Some(action) = p.actions.first() else {
            break;
        };
        steps += 1;
        taken.push(action.clone());
        if let Some(op) = operator(task, action).filter(|&o| task.operators[o].applicable(&state)) {
            task.operators[op].apply_into(&state, &mut next);
            std::mem::swap(&mut state, &mut next);
            executable += 1;
        }
    }
    let success = task.is_goal(&state);
    if ep.feedback {
        agent.feedback(ep.id, success)?;
    }
    let goals_met = task.goals_met(&state);
    Ok(record(
        ep,
        &total,
        success,
        goals_met,
        executable,
        steps,
        taken.join("\n"),
        0,
    ))
}

#[allow(clippy::too_many_arguments)]
fn record(
    ep: &Episode<'_>,
    p: &Proposal,
    success: bool,
    goals_met: usize,
    executable: usize,
    steps: usize,
    plan: String,
    dropped: usize,
) -> TaskRecord {
    TaskRecord {
        score: ProblemScore {
            problem: ep.name.to_string(),
            success,
            goals_met,
            goals: ep.task.goal.len(),
            steps,
            executable,
            plan,
        },
        optimal: ep.optimal,
        seconds: p.seconds,
        tokens_in: p.tokens_in,
        tokens_out: p.tokens_out,
        dropped,
    }
}

/// The operator an action line names, if it is one of the task's.
fn operator(task: &GroundTask, line: &str) -> Option<usize> {
    let step = Step::parse(line)?;
    let r = task.resolve(&step, "action").ok()?;
    task.operator(r.schema, &r.args)
}

/// `problem` with its `:init` replaced by what holds in `state`: the atoms that never
/// change (static ones, PDDLGym's action literals) as written, then the task's facts that
/// are true in `state`.
pub fn observed_state(
    problem: &Problem,
    task: &GroundTask,
    fluent: &HashSet<String>,
    state: &State,
) -> Problem {
    let mut p = problem.clone();
    p.init.retain(|f| !fluent.contains(&f.to_string()));
    p.init.extend(state.facts().map(|f| {
        let a = &task.facts[f as usize];
        Fact {
            predicate: task.predicates[a.predicate as usize].clone(),
            args: a
                .args
                .iter()
                .map(|&o| task.objects[o as usize].clone())
                .collect(),
        }
    }));
    p
}

/// `problem` with `round(fraction · n)` of its n observation facts removed (chosen by a
/// Fisher-Yates shuffle seeded with `seed`); PDDLGym's action literals are not
/// observations and stay. Returns the problem and how many facts were removed.
pub fn drop_facts(
    domain: &Domain,
    problem: &Problem,
    fraction: f64,
    seed: u64,
) -> (Problem, usize) {
    let obs: Vec<*const Fact> = prompt::observation(domain, problem)
        .into_iter()
        .map(|f| f as *const Fact)
        .collect();
    let k = ((fraction.clamp(0.0, 1.0) * obs.len() as f64).round() as usize).min(obs.len());
    let mut idx: Vec<usize> = (0..obs.len()).collect();
    let mut rng = Rng::new(seed);
    for i in (1..idx.len()).rev() {
        idx.swap(i, rng.below(i + 1));
    }
    let gone: HashSet<*const Fact> = idx[..k].iter().map(|&i| obs[i]).collect();
    let mut p = problem.clone();
    p.init = problem
        .init
        .iter()
        .filter(|f| !gone.contains(&(*f as *const Fact)))
        .cloned()
        .collect();
    (p, k)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::agent::PlannerAgent;
    use crate::planner;

    const DOMAIN: &str = "(define (domain d) (:predicates (at ?x) (link ?x ?y) (go ?x ?y))
      (:action go :parameters (?x ?y) :precondition (and (go ?x ?y) (at ?x) (link ?x ?y))
        :effect (and (at ?y) (not (at ?x)))))";
    const PROBLEM: &str = "(define (problem p) (:domain d) (:objects a b c)
      (:init (go a b) (go b c) (go a c) (at a) (link a b) (link b c)) (:goal (and (at c))))";

    fn fixture() -> (Domain, Problem, GroundTask) {
        let d = Domain::parse(DOMAIN, "d").unwrap();
        let p = Problem::parse(PROBLEM, "p", &d).unwrap();
        let t = GroundTask::new(&d, &p).unwrap();
        (d, p, t)
    }

    /// Replays a fixed script, one entry per call.
    struct Script(Vec<Vec<&'static str>>, Vec<bool>);
    impl Agent for Script {
        fn plan(&mut self, _: u64, _: &Domain, _: &Problem) -> Result<Proposal, EvalError> {
            let a = if self.0.is_empty() {
                vec![]
            } else {
                self.0.remove(0)
            };
            Ok(Proposal {
                actions: a.into_iter().map(String::from).collect(),
                seconds: 0.5,
                tokens_in: 10,
                tokens_out: 3,
            })
        }
        fn feedback(&mut self, _: u64, s: bool) -> Result<(), EvalError> {
            self.1.push(s);
            Ok(())
        }
        fn reset(&mut self) -> Result<(), EvalError> {
            Ok(())
        }
    }

    #[test]
    fn open_loop_judges_on_the_true_task_and_feeds_back() {
        let (d, p, t) = fixture();
        let ep = Episode {
            id: 1,
            name: "p",
            domain: &d,
            problem: &p,
            task: &t,
            optimal: Some(2),
            feedback: true,
        };
        let mut planner = PlannerAgent::new(planner::Config::optimal(), None);
        let r = open_loop(&mut planner, &ep, &p, 0).unwrap();
        assert!(r.score.success && r.score.steps == 2 && r.optimal == Some(2));
        let mut bad = Script(vec![vec!["go a b", "go a b"]], vec![]);
        let r = open_loop(&mut bad, &ep, &p, 0).unwrap();
        assert_eq!(
            (r.score.success, r.score.executable, r.score.steps),
            (false, 1, 2)
        );
        assert_eq!(bad.1, vec![false]);
    }

    #[test]
    fn closed_loop_steps_the_state_and_skips_bad_actions() {
        let (d, p, t) = fixture();
        let ep = Episode {
            id: 1,
            name: "p",
            domain: &d,
            problem: &p,
            task: &t,
            optimal: Some(2),
            feedback: true,
        };
        // An inapplicable action, an unknown one, then the plan.
        let mut s = Script(
            vec![
                vec!["go b c"],
                vec!["fly a"],
                vec!["go a b", "x"],
                vec!["go b c"],
            ],
            vec![],
        );
        let r = closed_loop(&mut s, &ep, 10).unwrap();
        assert_eq!(
            (r.score.success, r.score.steps, r.score.executable),
            (true, 4, 2)
        );
        assert_eq!(r.seconds, 2.0);
        assert_eq!(s.1, vec![true]);
        // The budget ends the episode.
        let mut s = Script(vec![vec!["go a b"], vec!["go a b"], vec!["go b c"]], vec![]);
        let r = closed_loop(&mut s, &ep, 2).unwrap();
        assert_eq!(
            (r.score.success, r.score.steps, r.score.goals_met),
            (false, 2, 0)
        );
        // The planner re-plans from each observed state.
        let mut planner = PlannerAgent::new(planner::Config::optimal(), None);
        let r = closed_loop(&mut planner, &ep, 10).unwrap();
        assert_eq!((r.score.success, r.score.steps), (true, 2));
    }

    #[test]
    fn observations_follow_the_state_and_drop_facts() {
        let (d, p, t) = fixture();
        let fluent: HashSet<String> = (0..t.facts.len() as u32).map(|f| t.fact_name(f)).collect();
        let op = operator(&t, "go a b").unwrap();
        let s = t.operators[op].apply(&t.init);
        let o = observed_state(&p, &t, &fluent, &s);
        let names: Vec<String> = o.init.iter().map(|f| f.to_string()).collect();
        assert!(names.contains(&"(at b)".to_string()) && !names.contains(&"(at a)".to_string()));
        assert!(
            names.contains(&"(link a b)".to_string()) && names.contains(&"(go b c)".to_string())
        );
        // 3 observation facts (action literals excluded): 1/3 → 1 removed, seeded.
        let (q, k) = drop_facts(&d, &p, 0.34, 7);
        assert_eq!((k, q.init.len()), (1, p.init.len() - 1));
        assert_eq!(q, drop_facts(&d, &p, 0.34, 7).0);
        assert!(
            q.init.iter().filter(|f| f.predicate == "go").count() == 3,
            "action literals stay"
        );
        assert_eq!(drop_facts(&d, &p, 0.0, 1).0, p);
        // The planner on an observation without (at a) proves it unsolvable: no action.
        let mut gone = p.clone();
        gone.init.retain(|f| f.to_string() != "(at a)");
        let mut planner = PlannerAgent::new(planner::Config::optimal(), None);
        let ep = Episode {
            id: 1,
            name: "p",
            domain: &d,
            problem: &p,
            task: &t,
            optimal: Some(2),
            feedback: false,
        };
        let r = open_loop(&mut planner, &ep, &gone, 1).unwrap();
        assert_eq!((r.score.success, r.score.steps, r.dropped), (false, 0, 1));
        assert_eq!(planner.last, Some(planner::Status::Unsolvable));
    }
}
