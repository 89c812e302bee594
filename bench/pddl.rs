//! Benchmarks of the PDDL engine (`cargo bench --bench pddl`): parse + ground of every
//! minecraft_test and VirtualHome problem, and `apply` of a STRIPS operator. A plain
//! harness on `std::time::Instant`: each problem is timed `REPS` times and its median
//! kept; the table reports the median and the worst of those over the problems.
//! Results are recorded in bench/results/pddl.md.

use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use nesypr::pddl::{Domain, GroundTask, Problem, State};

const REPS: usize = 15;

fn median(v: &mut [Duration]) -> Duration {
    v.sort_unstable();
    v[v.len() / 2]
}

fn pddl_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e} (run tools/setup)", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "pddl"))
        .collect();
    v.sort();
    v
}

/// Times parse (domain and problem, from text in memory) + ground of each problem.
fn parse_ground(name: &str, domain: &Path, problems: &[PathBuf]) {
    let dtext = std::fs::read_to_string(domain).expect("domain file");
    let texts: Vec<String> = problems
        .iter()
        .map(|p| std::fs::read_to_string(p).expect("problem file"))
        .collect();
    let mut per_problem = vec![];
    let mut ground_only = vec![];
    for t in &texts {
        let mut all = vec![];
        let mut g = vec![];
        for _ in 0..REPS {
            let start = Instant::now();
            let d = Domain::parse(&dtext, "domain").expect("domain parses");
            let p = Problem::parse(t, "problem", &d).expect("problem parses");
            let mid = Instant::now();
            let task = GroundTask::new(&d, &p).expect("grounds");
            let end = Instant::now();
            black_box(task);
            all.push(end - start);
            g.push(end - mid);
        }
        per_problem.push(median(&mut all));
        ground_only.push(median(&mut g));
    }
    let n = per_problem.len();
    let med = median(&mut per_problem);
    let max = *per_problem.last().expect("at least one problem");
    let gmed = median(&mut ground_only);
    println!(
        "| parse + ground, {name} ({n} problems) | {:.3} ms | {:.3} ms | {:.3} ms |",
        med.as_secs_f64() * 1e3,
        max.as_secs_f64() * 1e3,
        gmed.as_secs_f64() * 1e3
    );
}

/// Times `apply_into` of one STRIPS operator (minecraft `move`) and its `applicable`.
fn apply(assets: &Path) {
    let d = Domain::from_file(&assets.join("pddlgym/minecraft.pddl")).expect("domain");
    let p = Problem::from_file(
        &assets.join("pddlgym/minecraft_test/test_problem0.pddl"),
        &d,
    )
    .expect("problem");
    let t = GroundTask::new(&d, &p).expect("grounds");
    let op = t
        .applicable(&t.init)
        .find(|&o| t.schemas[t.operators[o].schema as usize].name == "move")
        .expect("a move is applicable initially");
    let o = &t.operators[op];
    let mut out = State::empty(t.facts.len());
    const N: u32 = 10_000_000;
    let mut best = f64::MAX;
    for _ in 0..5 {
        let start = Instant::now();
        for _ in 0..N {
            o.apply_into(black_box(&t.init), &mut out);
            black_box(&out);
        }
        best = best.min(start.elapsed().as_secs_f64() / N as f64);
    }
    let mut best_app = f64::MAX;
    for _ in 0..5 {
        let start = Instant::now();
        for _ in 0..N {
            black_box(o.applicable(black_box(&t.init)));
        }
        best_app = best_app.min(start.elapsed().as_secs_f64() / N as f64);
    }
    println!(
        "| `apply_into` of {} ({} facts, {} add, {} del) | {:.1} ns | | |",
        t.operator_name(op),
        t.facts.len(),
        o.add.len(),
        o.del.len(),
        best * 1e9
    );
    println!(
        "| `applicable` of the same | {:.1} ns | | |",
        best_app * 1e9
    );
}

fn main() {
    let assets = nesypr::assets::dir();
    println!("| benchmark | median | worst | median of ground only |");
    println!("| --- | --- | --- | --- |");
    let mc = pddl_files(&assets.join("pddlgym/minecraft_test"));
    parse_ground(
        "minecraft_test",
        &assets.join("pddlgym/minecraft.pddl"),
        &mc,
    );
    let vh = assets.join("virtualhome");
    let mut probs = vec![];
    for task in std::fs::read_dir(vh.join("problem_pddl")).expect("problem_pddl") {
        probs.extend(pddl_files(&task.expect("entry").path()));
    }
    probs.sort();
    parse_ground("VirtualHome", &vh.join("virtualhome.pddl"), &probs);
    apply(&assets);
}
