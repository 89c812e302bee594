//! Per-plan latency of contrastive planning against plain greedy decoding (`without-cp`)
//! through the runtime, on the same PDDLGym minecraft test problems, with the latency
//! split (prefill, memory write, bank reconstruction, decode).
//!
//! Two runtimes over models/minecraft: one greedy (one branch, banks unused), one with
//! contrastive planning whose banks are first filled by planning `--train` train problems
//! with the validator's verdict as feedback (so that test tasks match entries that differ
//! from their own procedures, and the two branches differ). Then each test problem is
//! planned by both, alternately, so that both see the same machine load. Prints Markdown.
//!
//! Usage: cargo bench --bench plan -- [--problems N] [--train N] [--constrain MODE]
//!        [--max-tokens N] [--threads N]

use std::path::Path;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use nesypr::decode::{Ablation, Mode};
use nesypr::pddl::{Domain, Problem};
use nesypr::runtime::{PlanOutcome, Runtime, RuntimeOptions};

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

/// `pddlgym/<rel>` of the asset folder.
fn problem(d: &Domain, rel: &str) -> Result<Problem> {
    let path = nesypr::assets::dir().join("pddlgym").join(rel);
    Problem::from_file(&path, d).with_context(|| path.display().to_string())
}

/// One problem's (greedy, contrastive) figures: per-plan total ms, decode ms per token.
#[derive(Clone, Copy)]
struct Pair {
    plan: (f64, f64),
    token: (f64, f64),
}

impl Pair {
    fn of(g: &PlanOutcome, c: &PlanOutcome) -> Self {
        let per_token = |o: &PlanOutcome| ms(o.latency.decode) / o.tokens_out.max(1) as f64;
        Self {
            plan: (ms(g.latency.total()), ms(c.latency.total())),
            token: (per_token(g), per_token(c)),
        }
    }
}

fn row(label: &str, name: &str, o: &PlanOutcome) -> String {
    let l = &o.latency;
    format!(
        "| {name} | {label} | {} | {} | {} | {} | {:.0} | {:.0} | {:.3} | {:.0} | {:.1} | {:.0} |",
        o.branches,
        o.tokens_out,
        o.forced,
        o.matched.1,
        ms(l.prefill),
        ms(l.memory),
        ms(l.reconstruct),
        ms(l.decode),
        ms(l.decode) / o.tokens_out.max(1) as f64,
        ms(l.total()),
    )
}

fn main() -> Result<()> {
    let (mut problems, mut train, mut threads, mut max_tokens) = (20usize, 10usize, 2usize, 128);
    let mut constrain = Mode::None;
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--problems" => problems = value()?.parse()?,
            "--train" => train = value()?.parse()?,
            "--threads" => threads = value()?.parse()?,
            "--max-tokens" => max_tokens = value()?.parse()?,
            "--constrain" => constrain = value()?.parse()?,
            "--bench" => {}
            _ => bail!("unknown flag {flag}"),
        }
    }
    let bundle = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/minecraft");
    let opts = |ablation| RuntimeOptions {
        ablation,
        constrain,
        threads,
        max_plan_tokens: max_tokens,
        ..RuntimeOptions::default()
    };
    let mut greedy = Runtime::open(&bundle, opts(Ablation::WithoutCp))?;
    let mut cp = Runtime::open(&bundle, opts(Ablation::Full))?;
    let d = Domain::from_file(&nesypr::assets::dir().join("pddlgym/minecraft.pddl"))?;
    let mut solved = 0;
    for i in 0..train {
        let p = problem(&d, &format!("minecraft/problem{i}.pddl"))?;
        let o = cp.plan(i as u64, &d, &p)?;
        solved += usize::from(o.success());
        cp.feedback(i as u64, o.success())?;
    }
    let banks = cp.banks().context("a memory bundle has banks")?;
    let layers = banks.shape().layers;
    let count = |pol| (0..layers).map(|l| banks.len(l, pol)).sum::<usize>();
    println!(
        "Banks after {train} train problems ({solved} solved): {} entries in M+, {} in M- \
         (all layers); constraint {constrain:?}, at most {max_tokens} plan tokens, {threads} threads.",
        count(nesypr::bank::Polarity::Plus),
        count(nesypr::bank::Polarity::Minus),
    );
    println!();
    println!(
        "| problem | decoding | branches | tokens out | forced | matched in M- | prefill ms | \
         memory write ms | reconstruction ms | decode ms | decode ms/token | total ms |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    let (mut all, mut two) = (vec![], vec![]);
    for i in 0..problems {
        let p = problem(&d, &format!("minecraft_test/test_problem{i}.pddl"))?;
        let name = format!("test_problem{i}");
        let id = 1000 + i as u64;
        let g = greedy.plan(id, &d, &p)?;
        let c = cp.plan(id, &d, &p)?;
        println!("{}", row("greedy (without-cp)", &name, &g));
        println!("{}", row("contrastive (full)", &name, &c));
        let pair = Pair::of(&g, &c);
        if c.branches == 2 {
            two.push(pair);
        }
        all.push(pair);
    }
    println!();
    println!("| summary (medians) | problems | greedy | contrastive | ratio |");
    println!("| --- | --- | --- | --- | --- |");
    for (label, set) in [("all problems", &all), ("where two branches ran", &two)] {
        let n = set.len();
        let col = |f: fn(&Pair) -> f64| median(set.iter().map(f).collect());
        let (gt, ct) = (col(|p| p.plan.0), col(|p| p.plan.1));
        let (gd, cd) = (col(|p| p.token.0), col(|p| p.token.1));
        println!(
            "| per-plan latency, ms, {label} | {n} | {gt:.0} | {ct:.0} | {:.2}× |",
            ct / gt
        );
        println!(
            "| decode ms per plan token, {label} | {n} | {gd:.1} | {cd:.1} | {:.2}× |",
            cd / gd
        );
    }
    Ok(())
}
