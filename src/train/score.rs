//! Scores greedy plans on a split with the PDDL engine's validator: the paper's CSR (the
//! plan is executable and reaches the goal), CGC (the share of the goal's top-level
//! conjuncts that hold in the state reached) and Exe (the share of generated actions
//! that execute: a plan runs until its first unreadable, unknown or inapplicable action,
//! and every action from there on counts as not executable).

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;

use crate::bundle::Manifest;
use crate::decode::Mode;
use crate::pddl::{Domain, GroundTask, Problem};
use crate::planner::{self, Status};
use crate::runtime::{PlanOutcome, Runtime, RuntimeOptions, check_plan};

use super::{TrainConfig, TrainError, problem_files};

/// One problem's outcome.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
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

impl ProblemScore {
    /// The score of a plan the runtime made for `problem`.
    pub fn from_outcome(problem: String, out: &PlanOutcome) -> Self {
        let v = &out.validation;
        Self {
            problem,
            success: out.success(),
            goals_met: v.goals_met(),
            goals: v.goals.len(),
            steps: out.actions.len(),
            executable: v.applied,
            plan: out.text.clone(),
        }
    }
}

/// Runs `text` (compact plan lines) on `task`: (success, goals met, actions executed,
/// actions).
pub fn judge(task: &GroundTask, text: &str) -> (bool, usize, usize, usize) {
    let (actions, v) = check_plan(task, text);
    let ok = v.valid() && v.steps == actions.len();
    (ok, v.goals_met(), v.applied, actions.len())
}

/// Which problems to score.
#[derive(Debug, Clone, Copy)]
pub struct Split<'a> {
    /// The domain file, relative to the asset folder.
    pub domain: &'a str,
    /// The problem folder, relative to the asset folder.
    pub folder: &'a str,
    /// Only these problems of the folder (paths relative to it); all when empty.
    pub problems: &'a [String],
    /// At most this many (solvable) problems, in name order.
    pub limit: Option<usize>,
}

/// Plans for every solvable problem of the split, the runtimes in `rts` planning at once (one
/// thread each, taking the next problem as they finish; the task id is the problem's index
/// in the folder); `on_problem` sees each result as it comes, in the order they finish.
/// The scores come back in name order, so any number of runtimes gives the same split
/// score. A problem scored in `done` (an earlier run's, by name) is taken from there, not
/// planned again.
pub fn score_split(
    rts: &mut [Runtime],
    split: Split<'_>,
    done: &[ProblemScore],
    on_problem: &mut dyn FnMut(&ProblemScore),
) -> Result<SplitScore, TrainError> {
    let data = |e: &dyn std::fmt::Display| TrainError::Data(e.to_string());
    let domain =
        Domain::from_file(&crate::assets::dir().join(split.domain)).map_err(|e| data(&e))?;
    let mut out = SplitScore::default();
    // (task id, name, problem) of every solvable problem, in name order.
    let mut problems = Vec::new();
    for (id, file) in problem_files(split.folder, split.problems)?
        .into_iter()
        .enumerate()
    {
        if split.limit.is_some_and(|l| problems.len() >= l) {
            break;
        }
        let name = super::problem_name(split.folder, &file);
        let p = Problem::from_file(&file, &domain).map_err(|e| data(&e))?;
        let task = GroundTask::new(&domain, &p).map_err(|e| data(&e))?;
        if planner::search(&task, &planner::Config::satisficing())
            .is_ok_and(|r| r.status == Status::Unsolvable)
        {
            out.unsolvable.push(name);
            continue;
        }
        problems.push((id as u64, name, p));
    }
    // Each problem's slot: its earlier score, or planned now (the jobs, by slot).
    let mut scored: Vec<Option<ProblemScore>> = problems
        .iter()
        .map(|(_, name, _)| done.iter().find(|d| &d.problem == name).cloned())
        .collect();
    let jobs: Vec<_> = (0..problems.len())
        .filter(|&at| scored[at].is_none())
        .collect();
    let next = AtomicUsize::new(0);
    let (tx, rx) = mpsc::channel();
    std::thread::scope(|sc| -> Result<(), TrainError> {
        for rt in rts.iter_mut() {
            let (tx, jobs, next, problems, domain) = (tx.clone(), &jobs, &next, &problems, &domain);
            sc.spawn(move || {
                while let Some(&at) = jobs.get(next.fetch_add(1, Ordering::Relaxed)) {
                    let (id, name, p) = &problems[at];
                    let s = rt
                        .plan(*id, domain, p)
                        .map(|o| ProblemScore::from_outcome(name.clone(), &o));
                    let failed = s.is_err();
                    if tx.send((at, s)).is_err() || failed {
                        break;
                    }
                }
            });
        }
        drop(tx);
        for (at, s) in rx {
            // The first error stops every runtime at its next problem.
            let s = s.inspect_err(|_| next.store(jobs.len(), Ordering::Relaxed))?;
            on_problem(&s);
            scored[at] = Some(s);
        }
        Ok(())
    })?;
    out.problems = scored.into_iter().flatten().collect();
    Ok(out)
}

/// The problems an earlier `nesypr score --jsonl FILE` run scored (one JSON object a line),
/// so that a run cut short can be completed; a missing file is an empty one. A line that
/// does not read (a torn last line of a killed run included) is an error naming it: cut
/// the file there to resume.
pub fn read_scores(path: &Path) -> Result<Vec<ProblemScore>, TrainError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(source) => {
            return Err(TrainError::Io {
                path: path.to_path_buf(),
                source,
            });
        }
    };
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, l)| {
            serde_json::from_str(l).map_err(|e| {
                TrainError::Data(format!(
                    "{}:{}: not a problem's score ({e}); remove the line to resume",
                    path.display(),
                    n + 1
                ))
            })
        })
        .collect()
}

/// One split's row of `nesypr score`.
#[derive(Debug, Clone)]
pub struct SplitRow {
    /// The problem folder's last component (e.g. `minecraft_test`).
    pub tag: String,
    pub score: SplitScore,
}

/// What `nesypr score` scores, and how.
#[derive(Debug, Clone)]
pub struct ScoreJob<'a> {
    /// `test`, `train`, `val` or a named split of the training config.
    pub split: &'a str,
    /// At most this many problems per domain.
    pub limit: Option<usize>,
    pub opts: RuntimeOptions,
    /// Runtimes planning at once.
    pub parallel: usize,
    /// An earlier run's scores (`read_scores`), taken as they are.
    pub done: &'a [ProblemScore],
    /// Write the figures into the manifest.
    pub record: bool,
}

/// `nesypr score`: greedy plans (the paper's "w/o CP": no banks) from the bundle in
/// `dir` on the job's split of every domain of its training config.
pub fn score_bundle(
    dir: &Path,
    job: ScoreJob<'_>,
    on_problem: &mut dyn FnMut(&ProblemScore),
) -> Result<Vec<SplitRow>, TrainError> {
    let ScoreJob {
        split,
        limit,
        opts,
        parallel,
        done,
        record,
    } = job;
    let manifest = Manifest::read(dir)?;
    let cfg: TrainConfig = toml::from_str(&manifest.training.config)
        .map_err(|e| TrainError::Data(format!("{}: the training config: {e}", dir.display())))?;
    if !done.is_empty() && cfg.domains.len() > 1 {
        return Err(TrainError::Data(format!(
            "{}: an earlier run's scores name problems by file within their folder, and this \
             bundle has {} domains whose names may repeat: score it without resuming",
            dir.display(),
            cfg.domains.len()
        )));
    }
    let mut suffix = if opts.without_memory { ".base" } else { "" }.to_string();
    // Figures under a decoding constraint are recorded under its name.
    match opts.constrain {
        Mode::None => {}
        Mode::Grammar => suffix.push_str(".grammar"),
        Mode::Applicable => suffix.push_str(".applicable"),
    }
    let mut rts = (0..parallel.max(1))
        .map(|_| Runtime::open(dir, opts.clone()))
        .collect::<Result<Vec<_>, _>>()?;
    let mut rows = Vec::new();
    for d in &cfg.domains {
        let (folder, problems, tag) = d.split(split)?;
        let score = score_split(
            &mut rts,
            Split {
                domain: &d.domain,
                folder,
                problems,
                limit,
            },
            done,
            on_problem,
        )?;
        rows.push(SplitRow { tag, score });
    }
    if record {
        // Read again: another scoring run of the same bundle may have recorded meanwhile.
        let mut m = Manifest::read(dir)?;
        for r in &rows {
            let (t, s) = (&r.tag, &r.score);
            m.metrics.insert(format!("{t}{suffix}.csr"), s.csr());
            m.metrics.insert(format!("{t}{suffix}.cgc"), s.cgc());
            m.metrics.insert(format!("{t}{suffix}.exe"), s.exe());
            m.metrics
                .insert(format!("{t}{suffix}.problems"), s.problems.len() as f64);
        }
        m.write(dir)?;
    }
    Ok(rows)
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

    #[test]
    fn earlier_scores_are_read_back_and_a_torn_line_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.jsonl");
        assert!(read_scores(&path).unwrap().is_empty());
        let line = r#"{"problem":"p1.pddl","success":true,"goals_met":1,"goals":1,"steps":2,"executable":2,"plan":"a\nb\n"}"#;
        std::fs::write(&path, format!("{line}\n\n{line}\n")).unwrap();
        let got = read_scores(&path).unwrap();
        assert_eq!(got.len(), 2);
        assert_eq!((got[0].problem.as_str(), got[0].steps), ("p1.pddl", 2));
        std::fs::write(&path, format!("{line}\n{{\"problem\":\"p2")).unwrap();
        let e = read_scores(&path).unwrap_err().to_string();
        assert!(e.contains("s.jsonl:2:"), "{e}");
    }
}
