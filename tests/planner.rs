//! The planner on the real assets: every PDDLGym (minecraft, rearrangement,
//! glibrearrangement; train and test) and VirtualHome problem is solved with a plan the
//! PDDL engine's validator accepts, or proven unsolvable (exactly the problems listed in
//! docs/planner.md); optimal A* agrees with itself under two admissible heuristics on a
//! subset; limits end with their status; `nesypr solve` exits with the documented codes.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use nesypr::pddl::{Domain, GroundTask, Problem, parse_plan};
use nesypr::planner::{self, Config, Engine, HeuristicKind, SearchResult, Status};

/// The problems no plan exists for (docs/planner.md), as `suite/file`.
const UNSOLVABLE: &[&str] = &[
    "minecraft/problem18.pddl",
    "minecraft_test/test_problem163.pddl",
    "minecraft_test/test_problem174.pddl",
    "minecraft_test/test_problem233.pddl",
    "minecraft_test/test_problem236.pddl",
    "minecraft_test/test_problem261.pddl",
    "minecraft_test/test_problem305.pddl",
    "minecraft_test/test_problem334.pddl",
    "minecraft_test/test_problem340.pddl",
    "minecraft_test/test_problem375.pddl",
    "minecraft_test/test_problem59.pddl",
    "minecraft_test/test_problem84.pddl",
    "Wash_hands/562_1.pddl",
    "Wash_hands/750_2.pddl",
    "Write_an_email/407_1.pddl",
    "Write_an_email/430_1.pddl",
    "Write_an_email/622_1.pddl",
    "Write_an_email/699_1.pddl",
    "Write_an_email/824_1.pddl",
    "Write_an_email/996_2.pddl",
];

/// (domain file, problem files sorted, name of each as `folder/file`).
fn suites() -> Vec<(PathBuf, Vec<(PathBuf, String)>)> {
    let a = nesypr::assets::dir();
    let list = |dir: &Path| -> Vec<(PathBuf, String)> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
            .unwrap_or_else(|e| panic!("{}: {e} (run tools/setup)", dir.display()))
            .map(|e| e.expect("directory entry").path())
            .filter(|p| p.extension().is_some_and(|x| x == "pddl"))
            .collect();
        v.sort();
        v.into_iter()
            .map(|p| {
                let folder = p.parent().and_then(|d| d.file_name()).expect("folder");
                let name = format!(
                    "{}/{}",
                    folder.to_string_lossy(),
                    p.file_name().expect("file").to_string_lossy()
                );
                (p, name)
            })
            .collect()
    };
    let mut out = vec![];
    for d in ["minecraft", "rearrangement", "glibrearrangement"] {
        let mut problems = list(&a.join("pddlgym").join(d));
        problems.extend(list(&a.join("pddlgym").join(format!("{d}_test"))));
        out.push((a.join(format!("pddlgym/{d}.pddl")), problems));
    }
    let vh = a.join("virtualhome");
    let mut tasks: Vec<PathBuf> = std::fs::read_dir(vh.join("problem_pddl"))
        .expect("virtualhome problems")
        .map(|e| e.expect("directory entry").path())
        .collect();
    tasks.sort();
    let problems = tasks.iter().flat_map(|t| list(t)).collect();
    out.push((vh.join("virtualhome.pddl"), problems));
    out
}

fn ground(domain: &Domain, problem: &Path) -> GroundTask {
    let p = Problem::from_file(problem, domain).expect("problem parses");
    GroundTask::new(domain, &p).expect("problem grounds")
}

/// Checks a solved result's plan with the PDDL engine's validator (through the text form
/// `nesypr solve` prints) and returns its length.
fn check(task: &GroundTask, r: &SearchResult, name: &str) -> usize {
    let text = planner::plan_text(task, &r.plan);
    let steps = parse_plan(&text, name).expect("plan text reads back");
    let v = task.validate(&steps, name);
    assert!(v.valid(), "{name}: invalid plan\n{text}\n{v}");
    r.plan.len()
}

#[test]
fn every_problem_is_solved_or_proven_unsolvable() {
    let mut unsolvable = vec![];
    let mut solved = 0;
    for (domain, problems) in suites() {
        let d = Domain::from_file(&domain).expect("domain parses");
        for (path, name) in &problems {
            let task = ground(&d, path);
            let r = planner::search(&task, &Config::satisficing()).expect("search runs");
            match r.status {
                Status::Solved => {
                    check(&task, &r, name);
                    solved += 1;
                }
                Status::Unsolvable => unsolvable.push(name.clone()),
                s => panic!("{name}: {s}"),
            }
        }
    }
    unsolvable.sort();
    let mut expected: Vec<String> = UNSOLVABLE.iter().map(|s| s.to_string()).collect();
    expected.sort();
    assert_eq!(unsolvable, expected);
    // 30 + 400 + 20 + 400 + 20 + 100 PDDLGym and 338 VirtualHome problems.
    assert_eq!(solved + unsolvable.len(), 1308);
}

/// A* with LM-cut and A* with h_max must find plans of the same (optimal) length, never
/// longer than the greedy plan, and so must A* with LM-cut on the whole task (no
/// relevance pruning); on every 10th PDDLGym problem and every 30th VirtualHome problem.
/// h_max and the unpruned search get 5 s a problem (on VirtualHome's Browse_internet/384_1
/// h_max needs minutes); bench/planner compares the optimal lengths with Fast Downward's.
#[test]
fn optimal_lengths_agree_across_admissible_heuristics() {
    let (mut compared, mut unpruned) = (0, 0);
    for (domain, problems) in suites() {
        let d = Domain::from_file(&domain).expect("domain parses");
        let step = if d.name == "virtualhome" { 30 } else { 10 };
        for (path, name) in problems.iter().step_by(step) {
            let task = ground(&d, path);
            let lmcut = planner::search(&task, &Config::optimal()).expect("search runs");
            let hmax_cfg = Config {
                heuristic: HeuristicKind::Hmax,
                timeout: Some(Duration::from_secs(5)),
                ..Config::optimal()
            };
            let hmax = planner::search(&task, &hmax_cfg).expect("search runs");
            if hmax.status == Status::Timeout {
                continue;
            }
            let greedy = planner::search(&task, &Config::satisficing()).expect("search runs");
            assert_eq!(lmcut.status, hmax.status, "{name}");
            assert_eq!(lmcut.status, greedy.status, "{name}");
            if lmcut.status != Status::Solved {
                continue;
            }
            assert!(lmcut.optimal && hmax.optimal);
            let n = check(&task, &lmcut, name);
            assert_eq!(n, check(&task, &hmax, name), "{name}");
            assert!(n <= check(&task, &greedy, name), "{name}");
            // LM-cut dominates h_max: its bound at the root is at least h_max's.
            assert!(lmcut.stats.initial_h >= hmax.stats.initial_h, "{name}");
            compared += 1;
            let whole_cfg = Config {
                prune_irrelevant: false,
                timeout: Some(Duration::from_secs(5)),
                ..Config::optimal()
            };
            let whole = planner::search(&task, &whole_cfg).expect("search runs");
            if whole.status == Status::Solved {
                assert_eq!(whole.stats.relevant_operators, task.operators.len());
                assert_eq!(
                    n,
                    check(&task, &whole, name),
                    "{name}: pruning kept optimality"
                );
                unpruned += 1;
            }
        }
    }
    assert!(compared >= 90, "{compared}");
    assert!(unpruned >= 90, "{unpruned}");
}

fn minecraft(problem: &str) -> (Domain, PathBuf) {
    let a = nesypr::assets::dir().join("pddlgym");
    let d = Domain::from_file(&a.join("minecraft.pddl")).expect("domain parses");
    (d, a.join(problem))
}

#[test]
fn limits_end_with_their_status_and_runs_are_deterministic() {
    let (d, p) = minecraft("minecraft_test/test_problem5.pddl");
    let task = ground(&d, &p);
    for engine in [Engine::LazyGbfs, Engine::Gbfs, Engine::Astar] {
        let cfg = Config {
            engine,
            max_states: 2,
            ..Config::satisficing()
        };
        let r = planner::search(&task, &cfg).expect("search runs");
        assert_eq!(r.status, Status::MemoryLimit, "{engine:?}");
        assert!(r.stats.registered <= 2);
        let cfg = Config {
            engine,
            timeout: Some(Duration::ZERO),
            ..Config::satisficing()
        };
        assert_eq!(
            planner::search(&task, &cfg).expect("runs").status,
            Status::Timeout
        );
    }
    for cfg in [Config::satisficing(), Config::optimal()] {
        let a = planner::search(&task, &cfg).expect("search runs");
        let b = planner::search(&task, &cfg).expect("search runs");
        assert_eq!(a.status, Status::Solved);
        assert_eq!(a.plan, b.plan);
    }
    let zero = Config {
        engine: Engine::WeightedAstar(0),
        ..Config::satisficing()
    };
    assert!(planner::search(&task, &zero).is_err());
}

/// An unsolvable task whose relaxation reaches the goal (each action uses up the one
/// token the other needs): only exhausting the search space proves it, in every engine.
/// (Every unsolvable asset problem is already a dead end of the relaxation.)
#[test]
fn exhausted_search_proves_unsolvability() {
    let d = Domain::parse(
        "(define (domain t) (:requirements :strips)
           (:predicates (token) (q) (r))
           (:action a :parameters () :precondition (token) :effect (and (q) (not (token))))
           (:action b :parameters () :precondition (token) :effect (and (r) (not (token)))))",
        "t.pddl",
    )
    .expect("domain parses");
    let p = Problem::parse(
        "(define (problem t1) (:domain t) (:init (token)) (:goal (and (q) (r))))",
        "t1.pddl",
        &d,
    )
    .expect("problem parses");
    let task = GroundTask::new(&d, &p).expect("grounds");
    for engine in [
        Engine::LazyGbfs,
        Engine::Gbfs,
        Engine::WeightedAstar(5),
        Engine::Astar,
    ] {
        for heuristic in [
            HeuristicKind::Ff,
            HeuristicKind::LmCut,
            HeuristicKind::Blind,
        ] {
            let cfg = Config {
                engine,
                heuristic,
                ..Config::satisficing()
            };
            let r = planner::search(&task, &cfg).expect("search runs");
            assert_eq!(r.status, Status::Unsolvable, "{engine:?} {heuristic:?}");
            assert!(r.stats.initial_h.is_some());
            assert_eq!(r.stats.registered, 3, "{engine:?} {heuristic:?}");
        }
    }
}

#[test]
fn cli_prints_fd_plans_and_exits_with_documented_codes() {
    let a = nesypr::assets::dir().join("pddlgym");
    let run = |args: &[&str], problem: &str| {
        let out = Command::new(env!("CARGO_BIN_EXE_nesypr"))
            .arg("solve")
            .args(args)
            .arg(a.join("minecraft.pddl"))
            .arg(a.join(problem))
            .output()
            .expect("nesypr runs");
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
        )
    };
    let (code, out) = run(&["--optimal"], "minecraft_test/test_problem5.pddl");
    assert_eq!(code, Some(0), "{out}");
    assert!(out.contains("; cost = 5 (unit cost)"), "{out}");
    assert!(out.contains("solved (optimal)"), "{out}");
    assert_eq!(out.lines().filter(|l| l.starts_with('(')).count(), 5);
    assert_eq!(run(&[], "minecraft/problem18.pddl").0, Some(11));
    assert_eq!(
        run(&["--max-states", "2"], "minecraft_test/test_problem5.pddl").0,
        Some(22)
    );
    assert_eq!(
        run(&["--timeout", "0"], "minecraft_test/test_problem5.pddl").0,
        Some(23)
    );
    assert_eq!(
        run(&["--timeout=-1"], "minecraft/problem18.pddl").0,
        Some(1)
    );
    assert_eq!(
        run(&["--search", "dfs"], "minecraft/problem18.pddl").0,
        Some(1)
    );
}
