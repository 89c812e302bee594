//! Recorded results: each run's JSON and Markdown under `eval/results/<suite>/`, and the
//! summary `eval/results/README.md` rebuilt from every recorded run: our figures (mean ±
//! std over orders) beside the paper's (`eval/paper.json`, transcribed with table and
//! line), the comparison with the symbolic planners within time budgets (Fast Downward's
//! times from `bench/results/planner.json`), robustness to incomplete observations, the
//! continual-adaptation phases, and the CSR-across-phases plots (SVG, plotters).

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::EvalError;
use super::metrics::{MeanStd, PhaseMetrics};
use super::run::{AgentSpec, RunResult, SetResult};
use super::suite::SUITES;

/// The paper's numbers, relative to the repository root.
pub const PAPER_FILE: &str = "eval/paper.json";
/// Fast Downward's recorded per-problem times (bench/planner).
pub const FD_FILE: &str = "bench/results/planner.json";
/// Time budgets of the planner comparison, seconds.
pub const BUDGETS: [f64; 6] = [0.01, 0.1, 0.5, 1.0, 5.0, 10.0];

pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), EvalError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| EvalError::Json {
        path: path.into(),
        msg: e.to_string(),
    })?;
    write(path, &(text + "\n"))
}

fn write(path: &Path, text: &str) -> Result<(), EvalError> {
    let io = |source| EvalError::Io {
        path: path.into(),
        source,
    };
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(io)?;
    }
    // Written beside and renamed, so that a reader never sees half a file.
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|source| EvalError::Io {
        path: path.into(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|e| EvalError::Json {
        path: path.into(),
        msg: e.to_string(),
    })
}

pub(crate) fn progress(n: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(n);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{what} {{bar:30}} {{pos}}/{{len}} {{elapsed}} eta {{eta}} {{msg}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar
}

/// The checked-out commit (with `-dirty` when the tree has changes), for the record;
/// `NESYPR_COMMIT` says it where the binary runs outside its repository (the GPU machine
/// gets a copy of the tree without `.git`).
pub(crate) fn commit() -> String {
    if let Ok(c) = std::env::var("NESYPR_COMMIT") {
        return c;
    }
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let head = git(&["rev-parse", "--short", "HEAD"]).unwrap_or_else(|| "unknown".into());
    let dirty =
        git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
    if dirty { format!("{head}-dirty") } else { head }
}

/// The current time in UTC, `YYYY-MM-DDTHH:MM:SSZ`.
pub(crate) fn utc_now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    utc(secs)
}

/// Civil date of a Unix time (Howard Hinnant's days-to-civil).
fn utc(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + (m <= 2) as i64;
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

fn pm(m: &MeanStd) -> String {
    format!("{:.1} ± {:.1}", m.mean, m.std)
}

fn pm2(m: &MeanStd) -> String {
    format!("{:.2} ± {:.2}", m.mean, m.std)
}

fn pm3(m: &MeanStd) -> String {
    format!("{:.3} ± {:.3}", m.mean, m.std)
}

/// Writes a run's JSON and Markdown, then rebuilds the summary of `out`.
pub fn write_run(out: &Path, r: &RunResult) -> Result<(), EvalError> {
    let base = out.join(&r.suite).join(&r.config);
    write_json(&base.with_extension("json"), r)?;
    write(&base.with_extension("md"), &run_markdown(r))?;
    summary(out)
}

fn meta_line(r: &RunResult) -> String {
    let device = match &r.options.agent {
        AgentSpec::Nesypr { device, dtype, .. } if device != "cpu" => {
            format!(", model on {device} ({dtype})")
        }
        _ => String::new(),
    };
    let parallel = if r.meta.parallel > 1 {
        format!(
            " ({} streams at once in one batch; its streams took {:.0} s together)",
            r.meta.parallel, r.meta.stream_s
        )
    } else {
        String::new()
    };
    format!(
        "Recorded {} on {}{device} (load average at start: {}), commit {}, wall time {:.0} s{parallel}: `{}`",
        r.meta.date,
        r.meta.machine,
        r.meta.load_at_start,
        r.meta.commit,
        r.meta.wall_s,
        r.meta.command
    )
}

fn set_row(s: &SetResult) -> String {
    format!(
        "| {} | {} of {} × {} orders | {} | {} | {} | {} | {} |",
        s.set,
        s.tasks,
        s.of,
        s.streams.len(),
        pm(&s.csr),
        pm(&s.cgc),
        pm(&s.exe),
        pm2(&s.spl),
        pm3(&s.latency_s)
    )
}

const SET_HEADER: &str = "| set | tasks | CSR % | CGC % | Exe % | SPL | latency s |\n| --- | --- | --- | --- | --- | --- | --- |\n";

/// One run's page.
pub fn run_markdown(r: &RunResult) -> String {
    let mut s = format!("# {} · {}\n\n{}\n\n", r.suite, r.config, meta_line(r));
    s.push_str(
        "Mean ± sample std over orders (seeds 0..n); latency is the agent's time per task.\n\n",
    );
    s.push_str(SET_HEADER);
    for set in &r.sets {
        let _ = writeln!(s, "{}", set_row(set));
    }
    for set in &r.sets {
        let _ = write!(s, "\n## CSR after each phase, {} (%)\n\n| phase |", set.set);
        let n = set.csr_by_phase.len();
        for k in 1..=n {
            let _ = write!(s, " {k} |");
        }
        s.push_str("\n| --- |");
        s.push_str(&" --- |".repeat(n));
        s.push_str("\n| CSR |");
        for m in &set.csr_by_phase {
            let _ = write!(s, " {:.1} |", m.mean);
        }
        s.push('\n');
        if let Some(c) = continual_mean(set) {
            s.push_str(&continual_table(&c));
        }
    }
    s
}

/// Table 4's metrics per phase, averaged over the set's orders.
fn continual_mean(set: &SetResult) -> Option<Vec<PhaseMetrics>> {
    let all: Vec<&Vec<PhaseMetrics>> = set
        .streams
        .iter()
        .filter_map(|s| s.continual.as_ref())
        .collect();
    let first = all.first()?;
    let n = all.len() as f64;
    Some(
        (0..first.len())
            .map(|k| {
                let avg = |f: &dyn Fn(&PhaseMetrics) -> f64| {
                    all.iter().filter_map(|v| v.get(k)).map(f).sum::<f64>() / n
                };
                PhaseMetrics {
                    phase: k + 1,
                    tasks: first[k].tasks,
                    sr: avg(&|p| p.sr),
                    fwt: avg(&|p| p.fwt),
                    bwt: avg(&|p| p.bwt),
                    fr: avg(&|p| p.fr),
                    rr: avg(&|p| p.rr),
                }
            })
            .collect(),
    )
}

/// One metric of a phase.
type Field = fn(&PhaseMetrics) -> f64;

fn continual_table(c: &[PhaseMetrics]) -> String {
    let mut s = String::from(
        "\nContinual analysis (re-evaluation after each phase, mean over orders):\n\n| metric |",
    );
    for p in c {
        let _ = write!(s, " {} ({}) |", p.phase, p.tasks);
    }
    s.push_str("\n| --- |");
    s.push_str(&" --- |".repeat(c.len()));
    let rows: [(&str, Field); 5] = [
        ("SR", |p| p.sr),
        ("FWT", |p| p.fwt),
        ("BWT", |p| p.bwt),
        ("FR", |p| p.fr),
        ("RR", |p| p.rr),
    ];
    for (name, f) in rows {
        let _ = write!(s, "\n| {name} |");
        for p in c {
            let _ = write!(s, " {:.1} |", f(p));
        }
    }
    s.push('\n');
    s
}

/// A row of `eval/paper.json`.
#[derive(Debug, Clone, Deserialize)]
struct PaperRow {
    table: String,
    suite: Option<String>,
    method: String,
    line: usize,
    #[serde(default)]
    values: BTreeMap<String, (f64, f64)>,
    #[serde(default)]
    metric: Option<String>,
    #[serde(default)]
    phases: Vec<f64>,
}

#[derive(Debug, Clone, Deserialize)]
struct Paper {
    rows: Vec<PaperRow>,
}

/// Fast Downward's recorded satisficing run (lama-first) on one problem.
#[derive(Debug, Clone, Deserialize)]
struct FdRun {
    rc: i32,
    wall_s: f64,
}

#[derive(Debug, Clone, Deserialize)]
struct FdProblem {
    problem: String,
    fd_lama: FdRun,
}

#[derive(Debug, Clone, Deserialize)]
struct FdFile {
    problems: Vec<FdProblem>,
}

/// Asset-relative path of a problem named as in `bench/results/planner.json`.
fn fd_path(p: &str) -> String {
    match p.strip_prefix("virtualhome/") {
        Some(rest) => format!("virtualhome/problem_pddl/{rest}"),
        None => format!("pddlgym/{p}"),
    }
}

/// Every recorded run under `out`, by suite then config name.
fn recorded(out: &Path) -> Result<Vec<RunResult>, EvalError> {
    let mut runs = Vec::new();
    for suite in SUITES {
        let dir = out.join(suite.name);
        let Ok(rd) = std::fs::read_dir(&dir) else {
            continue;
        };
        let mut files: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "json"))
            .collect();
        files.sort();
        let mut these = Vec::new();
        for f in files {
            these.push(read_json::<RunResult>(&f)?);
        }
        // Each configuration, then its runs with facts removed.
        these.sort_by(|a, b| {
            let key = |r: &RunResult| {
                (
                    r.config.split("-drop").next().unwrap_or("").to_string(),
                    (r.options.drop * 100.0).round() as u32,
                )
            };
            key(a).cmp(&key(b))
        });
        runs.extend(these);
    }
    Ok(runs)
}

/// Rebuilds `out/README.md` and the plots from every recorded run.
pub fn summary(out: &Path) -> Result<(), EvalError> {
    let runs = recorded(out)?;
    let paper: Paper = read_json(Path::new(PAPER_FILE))?;
    let fd: Option<FdFile> = read_json(Path::new(FD_FILE)).ok();
    let mut s = String::from(
        "# Recorded evaluations\n\nRebuilt by every `nesypr eval` run from the JSON files beside this page \
         (one per suite and configuration; each names its machine, commit, date, load and wall time). \
         Ours: mean ± sample std over the orders run; the paper's: its reported mean ± std \
         (`eval/paper.json`: table and line of `../shared/seed/nesypr-paper.tex`). The paper's NeSyPr \
         uses LLaMA-3.2-1B (PDDLGym) and Qwen2.5-0.5B (VirtualHome); ours SmolLM2-135M.\n",
    );
    for suite in SUITES {
        let mine: Vec<&RunResult> = runs.iter().filter(|r| r.suite == suite.name).collect();
        if mine.is_empty() {
            continue;
        }
        let _ = write!(s, "\n## {}\n\n", suite.name);
        s.push_str("| configuration | set | tasks | CSR % | CGC % | Exe % | SPL | latency s |\n");
        s.push_str("| --- | --- | --- | --- | --- | --- | --- | --- |\n");
        for r in &mine {
            for set in &r.sets {
                let row = set_row(set);
                let _ = writeln!(
                    s,
                    "| [{}]({}/{}.md) |{}",
                    r.config,
                    r.suite,
                    r.config,
                    &row[1..]
                );
            }
        }
        s.push_str(&missing(&suite, &mine));
        let shown = |p: &&PaperRow| {
            p.suite.as_deref() == Some(suite.name)
                && (SHOWN.contains(&p.method.as_str()) || p.table.contains("tab:ana:abl"))
        };
        for p in paper.rows.iter().filter(shown) {
            for set in suite.sets {
                let get = |m: &str| p.values.get(&format!("{set}.{m}"));
                let Some(csr) = get("csr") else { continue };
                let f = |m: &str, d: usize| {
                    get(m).map_or("–".into(), |(a, b)| format!("{a:.d$} ± {b:.d$}"))
                };
                let _ = writeln!(
                    s,
                    "| paper: {} ({}, line {}) | {set} | | {:.1} ± {:.1} | {} | {} | {} | |",
                    p.method,
                    short_table(&p.table),
                    p.line,
                    csr.0,
                    csr.1,
                    f("cgc", 1),
                    f("exe", 1),
                    f("spl", 1)
                );
            }
        }
        for set in suite.sets {
            let curves: Vec<(String, Vec<f64>)> = mine
                .iter()
                .filter_map(|r| {
                    r.sets.iter().find(|x| x.set == *set).map(|x| {
                        (
                            r.config.clone(),
                            x.csr_by_phase.iter().map(|m| m.mean).collect(),
                        )
                    })
                })
                .collect();
            if curves.is_empty() {
                continue;
            }
            let file = format!("{}/csr-{set}.svg", suite.name);
            plot(
                &out.join(&file),
                &format!("{} {set}: CSR after each phase", suite.name),
                &curves,
            )?;
            let _ = writeln!(s, "\n![CSR across phases, {set}]({file})");
        }
        if let Some(fd) = &fd {
            s.push_str(&budget_table(&mine, fd));
        }
        s.push_str(&robustness_table(&mine));
        for r in &mine {
            for set in &r.sets {
                if let Some(c) = continual_mean(set) {
                    let _ = write!(
                        s,
                        "\n{} on {} ({} tasks, {} orders):\n",
                        r.config,
                        set.set,
                        set.tasks,
                        set.streams.len()
                    );
                    s.push_str(&continual_table(&c));
                }
            }
        }
    }
    let ca: Vec<&PaperRow> = paper.rows.iter().filter(|p| p.metric.is_some()).collect();
    if !ca.is_empty()
        && runs
            .iter()
            .any(|r| r.sets.iter().any(|s| continual_mean(s).is_some()))
    {
        let _ = write!(
            s,
            "\n## The paper's continual analysis ({})\n\n| method | metric |",
            ca[0].table
        );
        for k in 1..=15 {
            let _ = write!(s, " {k} |");
        }
        s.push_str("\n| --- | --- |");
        s.push_str(&" --- |".repeat(15));
        for p in ca {
            let _ = write!(
                s,
                "\n| {} (line {}) | {} |",
                p.method,
                p.line,
                p.metric.as_deref().unwrap_or("")
            );
            for v in &p.phases {
                let _ = write!(s, " {v:.1} |");
            }
        }
        s.push('\n');
    }
    write(&out.join("README.md"), &s)
}

/// The configurations issue 10 asks for, by file name; `-drop` runs of the open loop only.
const EXPECTED: [&str; 11] = [
    "full",
    "plus-only",
    "minus-only",
    "without-cp",
    "follow-plus",
    "follow-minus",
    "without-book",
    "base",
    "memoryless",
    "full-grammar",
    "full-applicable",
];

/// The table's last rows: what is not recorded for `suite`, said as such (a row of the
/// table must never be silently absent).
fn missing(suite: &super::Suite, mine: &[&RunResult]) -> String {
    let have: BTreeSet<&str> = mine.iter().map(|r| r.config.as_str()).collect();
    let mut want: Vec<String> = EXPECTED.iter().map(|c| c.to_string()).collect();
    if suite.mode == super::Loop::Open {
        for c in ["full", "planner", "fast-downward"] {
            want.extend([10, 30, 50].map(|d| format!("{c}-drop{d}")));
        }
        want.push("full-continual".into());
    }
    want.push("planner".into());
    let absent: Vec<String> = want
        .into_iter()
        .filter(|c| !have.contains(c.as_str()))
        .collect();
    let mut s = String::new();
    if !absent.is_empty() {
        let _ = writeln!(s, "| not run: {} | | | | | | | |", absent.join(", "));
    }
    // `memoryless` is the paper's memory-less baseline (the base LM fine-tuned the same
    // way, an adapter bundle); `base` is the base LM as it ships.
    s
}

/// The paper's rows shown beside ours: NeSyPr, the fine-tuned memory-less baseline
/// (BUTLER) and the strongest closed-loop baseline (DT-Mem); every ablation row.
const SHOWN: [&str; 3] = ["NeSyPr", "BUTLER", "DT-Mem"];

fn short_table(t: &str) -> &str {
    t.split('(')
        .nth(1)
        .and_then(|x| x.split(')').next())
        .unwrap_or(t)
}

/// A configuration's outcomes on one set: (config, set, problem → (success, seconds,
/// optimal length)).
type Timed = (String, String, BTreeMap<String, (bool, f64, Option<usize>)>);

/// Success within each time budget on the problems every agent ran: ours from the
/// recorded runs without dropped facts (first order: every problem once), Fast Downward's
/// lama-first from its recorded wall times (process start and Python translator included).
fn budget_table(runs: &[&RunResult], fd: &FdFile) -> String {
    let fd: BTreeMap<String, &FdRun> = fd
        .problems
        .iter()
        .map(|p| (fd_path(&p.problem), &p.fd_lama))
        .collect();
    let mut per: Vec<Timed> = Vec::new();
    for r in runs.iter().filter(|r| r.options.drop == 0.0) {
        for set in &r.sets {
            let Some(st) = set.streams.first() else {
                continue;
            };
            let m = st
                .records
                .iter()
                .map(|t| {
                    (
                        t.score.problem.clone(),
                        (t.score.success, t.seconds, t.optimal),
                    )
                })
                .collect();
            per.push((r.config.clone(), set.set.clone(), m));
        }
    }
    let sets: BTreeSet<&String> = per.iter().map(|p| &p.1).collect();
    let mut s = String::new();
    for set in sets {
        let rows: Vec<&Timed> = per.iter().filter(|p| &p.1 == set).collect();
        let common: Vec<&String> = fd
            .keys()
            .filter(|k| rows.iter().all(|r| r.2.contains_key(*k)))
            .collect();
        if common.is_empty() {
            continue;
        }
        // The hardest: the longest optimal plans (at most 10).
        let mut hard = common.clone();
        hard.sort_by_key(|k| std::cmp::Reverse(rows[0].2[*k].2.unwrap_or(0)));
        hard.truncate(10);
        let mut views = vec![("all", &common)];
        if common.len() > hard.len() {
            views.push(("hardest (longest optimal plans)", &hard));
        }
        for (title, probs) in views {
            let _ = write!(
                s,
                "\nSuccess (%) within a time budget per problem, {set}, {title}: {} problems run by every agent and by Fast Downward in `{FD_FILE}`. \
                 A task counts when it succeeded within the budget. Ours: time per task inside the process, on the run's machine and load \
                 (planner: grounding and search; NeSyPr: the runtime's latency, grounding, prefill, reconstruction and decoding); \
                 Fast Downward: the whole process, as recorded.\n\n| agent |",
                probs.len()
            );
            for b in BUDGETS {
                let _ = write!(s, " ≤ {b} s |");
            }
            s.push_str("\n| --- |");
            s.push_str(&" --- |".repeat(BUDGETS.len()));
            let pct = |ok: &dyn Fn(&String, f64) -> bool, b: f64| {
                100.0 * probs.iter().filter(|k| ok(k, b)).count() as f64 / probs.len() as f64
            };
            for r in &rows {
                let _ = write!(s, "\n| {} |", r.0);
                for b in BUDGETS {
                    let v = pct(&|k, b| r.2[k].0 && r.2[k].1 <= b, b);
                    let _ = write!(s, " {v:.1} |");
                }
            }
            s.push_str("\n| Fast Downward lama-first (recorded wall time) |");
            for b in BUDGETS {
                let v = pct(&|k, b| fd[k].rc == 0 && fd[k].wall_s <= b, b);
                let _ = write!(s, " {v:.1} |");
            }
            s.push('\n');
        }
    }
    s
}

/// CSR by fraction of observation facts removed, per configuration and set.
fn robustness_table(runs: &[&RunResult]) -> String {
    let mut cells: BTreeMap<(String, String), BTreeMap<u32, String>> = BTreeMap::new();
    for r in runs {
        let base = r
            .config
            .split("-drop")
            .next()
            .unwrap_or(&r.config)
            .to_string();
        let pctg = (r.options.drop * 100.0).round() as u32;
        for set in &r.sets {
            cells
                .entry((base.clone(), set.set.clone()))
                .or_default()
                .insert(pctg, format!("{} ({} tasks)", pm(&set.csr), set.tasks));
        }
    }
    if !cells.values().any(|m| m.keys().any(|&k| k > 0)) {
        return String::new();
    }
    let drops: BTreeSet<u32> = cells.values().flat_map(|m| m.keys().copied()).collect();
    let mut s = String::from(
        "\nCSR (%) with a seeded fraction of the observation's facts removed (the plan runs on the true task):\n\n| configuration | set |",
    );
    for d in &drops {
        let _ = write!(s, " {d} % removed |");
    }
    s.push_str("\n| --- | --- |");
    s.push_str(&" --- |".repeat(drops.len()));
    for ((c, set), m) in &cells {
        let _ = write!(s, "\n| {c} | {set} |");
        for d in &drops {
            let _ = write!(s, " {} |", m.get(d).map_or("–", String::as_str));
        }
    }
    s.push('\n');
    s
}

/// CSR (%) after each phase, one line per configuration.
fn plot(path: &Path, title: &str, curves: &[(String, Vec<f64>)]) -> Result<(), EvalError> {
    use plotters::prelude::*;
    let err = |e: &dyn std::fmt::Display| EvalError::Plot(format!("{}: {e}", path.display()));
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(|source| EvalError::Io {
            path: d.into(),
            source,
        })?;
    }
    let phases = curves.iter().map(|c| c.1.len()).max().unwrap_or(1).max(2);
    let root = SVGBackend::new(path, (720, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(44)
        .build_cartesian_2d(1f64..phases as f64, 0f64..100f64)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("phase")
        .y_desc("CSR %")
        .draw()
        .map_err(|e| err(&e))?;
    for (i, (name, ys)) in curves.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        chart
            .draw_series(LineSeries::new(
                ys.iter().enumerate().map(|(k, &y)| ((k + 1) as f64, y)),
                color.stroke_width(2),
            ))
            .map_err(|e| err(&e))?
            .label(name.as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_dates() {
        assert_eq!(utc(0), "1970-01-01T00:00:00Z");
        assert_eq!(utc(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(utc(1_797_154_205), "2026-12-13T09:30:05Z");
    }

    #[test]
    fn fd_names_map_to_asset_paths() {
        assert_eq!(
            fd_path("minecraft_test/test_problem0.pddl"),
            "pddlgym/minecraft_test/test_problem0.pddl"
        );
        assert_eq!(
            fd_path("virtualhome/Work/1_1.pddl"),
            "virtualhome/problem_pddl/Work/1_1.pddl"
        );
    }

    #[test]
    fn the_plot_is_an_svg() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a/csr.svg");
        plot(
            &p,
            "t",
            &[
                ("x".into(), vec![10.0, 20.0, 15.0]),
                ("y".into(), vec![50.0]),
            ],
        )
        .unwrap();
        let svg = std::fs::read_to_string(&p).unwrap();
        assert!(
            svg.starts_with("<svg") && svg.contains("<polyline") && svg.contains("\nx\n</text>")
        );
    }
}
