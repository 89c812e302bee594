//! Scores greedy plans on a split with the PDDL engine's validator: the paper's CSR (the
//! plan is executable and reaches the goal), CGC (the share of the goal's top-level
//! conjuncts that hold in the state reached) and Exe (the share of generated actions
//! that execute: a plan runs until its first unreadable, unknown or inapplicable action,
//! and every action from there on counts as not executable).

use crate::memory::{MemoryHook, MemoryWeights};
use crate::model::generate::{Stop, generate};
use crate::model::kv_cache::KvCache;
use crate::model::llama::Model;
use crate::model::tokenizer::Tokenizer;
use crate::pddl::{GroundTask, Problem, Step};
use crate::prompt::{self, View};

use super::{TrainError, label, prepare_domain, problem_files};

/// One problem's outcome.
#[derive(Debug, Clone)]
pub struct ProblemScore {
    pub problem: String,
    pub success: bool,
    pub goals_met: usize,
    pub goals: usize,
    /// Generated actions (non-empty lines).
    pub steps: usize,
    /// Of those, executed before the first failure.
    pub executable: usize,
    pub plan: String,
}

/// A split's outcome: per problem, and the problems left out as unsolvable.
#[derive(Debug, Clone, Default)]
pub struct SplitScore {
    pub problems: Vec<ProblemScore>,
    pub unsolvable: Vec<String>,
}

impl SplitScore {
    fn mean(&self, f: impl Fn(&ProblemScore) -> f64) -> f64 {
        if self.problems.is_empty() {
            return 0.0;
        }
        100.0 * self.problems.iter().map(f).sum::<f64>() / self.problems.len() as f64
    }

    /// Success rate, %.
    pub fn csr(&self) -> f64 {
        self.mean(|p| p.success as u8 as f64)
    }

    /// Goal-condition recall, %, averaged over problems.
    pub fn cgc(&self) -> f64 {
        self.mean(|p| p.goals_met as f64 / p.goals.max(1) as f64)
    }

    /// Executable actions, %, averaged over problems (an empty plan scores 0).
    pub fn exe(&self) -> f64 {
        self.mean(|p| p.executable as f64 / p.steps.max(1) as f64)
    }
}

/// Runs `text` (compact plan lines) on `task`.
pub fn judge(task: &GroundTask, text: &str) -> (bool, usize, usize, usize) {
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let mut steps = Vec::new();
    for (i, l) in lines.iter().enumerate() {
        let Some(mut s) = Step::parse(l) else { break };
        s.line = i + 1;
        steps.push(s);
    }
    // The validator stops at the first unknown, mistyped or inapplicable step.
    let v = task.validate(&steps, "plan");
    let ok = v.valid() && steps.len() == lines.len();
    (ok, v.goals_met(), v.applied, lines.len())
}

/// Which problems to score and how long a plan may be.
#[derive(Debug, Clone, Copy)]
pub struct Split<'a> {
    /// The domain file, relative to the asset folder.
    pub domain: &'a str,
    /// The problem folder, relative to the asset folder.
    pub folder: &'a str,
    /// At most this many (solvable) problems, in name order.
    pub limit: Option<usize>,
    pub max_tokens: usize,
}

/// Greedy plans for every solvable problem of the split, with the memory of `weights` or
/// the base model alone; `on_problem` sees each result as it comes.
pub fn score_split(
    model: &Model,
    tok: &Tokenizer,
    weights: Option<&MemoryWeights>,
    split: Split<'_>,
    on_problem: &mut dyn FnMut(&ProblemScore),
) -> Result<SplitScore, TrainError> {
    let Split {
        domain: domain_file,
        folder,
        limit,
        max_tokens,
    } = split;
    let data = |e: &dyn std::fmt::Display| TrainError::Data(e.to_string());
    let pd = prepare_domain(model, tok, domain_file)?;
    let mut out = SplitScore::default();
    let mut scratch = model.scratch(64, 1);
    let mut hook = weights.map(|w| MemoryHook::new(w, 1, 2048));
    let stop = Stop {
        max_tokens,
        tokens: tok.control_tokens().to_vec(),
    };
    for file in problem_files(folder, &[])? {
        if limit.is_some_and(|l| out.problems.len() >= l) {
            break;
        }
        let name = file
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        let p = Problem::from_file(&file, &pd.domain).map_err(|e| data(&e))?;
        let task = GroundTask::new(&pd.domain, &p).map_err(|e| data(&e))?;
        if label::shortest_plan(&task, 1_000_000).is_none() {
            out.unsolvable.push(name);
            continue;
        }
        let task_tokens = tok
            .encode(&prompt::task_part(&pd.domain, &p, &View::default()))
            .map_err(|e| data(&e))?;
        let from = pd.prefix_tokens.len();
        let plan_start = from + task_tokens.len() - 1;
        let mut cache = KvCache::with_prefix(
            model.config(),
            pd.prefix.clone(),
            task_tokens.len() + max_tokens + 1,
        );
        let out_gen = match hook.as_mut() {
            Some(h) => {
                h.begin(from, plan_start)?;
                let g = generate(
                    model,
                    &mut scratch,
                    &mut cache,
                    &task_tokens,
                    &stop,
                    h,
                    &mut |_, _| {},
                );
                h.check()?;
                g
            }
            None => generate(
                model,
                &mut scratch,
                &mut cache,
                &task_tokens,
                &stop,
                &mut (),
                &mut |_, _| {},
            ),
        }
        .map_err(|e| data(&e))?;
        let text = tok.decode(&out_gen.tokens).map_err(|e| data(&e))?;
        let (success, goals_met, executable, steps) = judge(&task, &text);
        let s = ProblemScore {
            problem: name,
            success,
            goals_met,
            goals: task.goal.len(),
            steps,
            executable,
            plan: text,
        };
        on_problem(&s);
        out.problems.push(s);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pddl::Domain;

    #[test]
    fn judge_counts_executable_prefix() {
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
        assert_eq!(judge(&t, "go a b\ngo b c\n"), (true, 1, 2, 2));
        // An inapplicable second step: 1 of 3 executable.
        assert_eq!(judge(&t, "go a b\ngo a b\ngo b c"), (false, 0, 1, 3));
        // An unknown object ends the run there.
        assert_eq!(judge(&t, "go a b\ngo b zz\ngo b c"), (false, 0, 1, 3));
        // Garbage after a valid plan is not a success.
        assert_eq!(judge(&t, "go a b\ngo b c\nhello world"), (false, 1, 2, 3));
        assert_eq!(judge(&t, ""), (false, 0, 0, 0));
    }
}
