//! Summaries of recorded per-plan runs: a table on stderr after a run, and
//! bench/results/plan.md + plan.svg from several runs, beside the paper's device table and
//! Fast Downward's recorded wall times on the same problems.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use plotters::prelude::*;

use super::{PlanRow, Run};

/// The paper's device table (average latency per plan, memory).
const PAPER: [(&str, f64, &str); 2] = [
    ("paper: RTX A6000", 1.5, "1.9 GB"),
    ("paper: Jetson Orin", 5.0, "4.3-8.6 GB"),
];

pub fn now_utc() -> String {
    std::process::Command::new("date")
        .args(["-u", "+%Y-%m-%dT%H:%M:%SZ"])
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}

/// min, avg, max, p50, p95 of `v` (nearest rank).
fn stats(v: &[f64]) -> [f64; 5] {
    if v.is_empty() {
        return [0.0; 5];
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let rank = |p: f64| s[((p * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1];
    [
        s[0],
        s.iter().sum::<f64>() / s.len() as f64,
        s[s.len() - 1],
        rank(0.5),
        rank(0.95),
    ]
}

fn mean(rows: &[&PlanRow], f: impl Fn(&PlanRow) -> f64) -> f64 {
    rows.iter().map(|r| f(r)).sum::<f64>() / rows.len().max(1) as f64
}

/// Rows grouped by (suite, rule), in suite order.
fn groups(run: &Run) -> BTreeMap<(usize, String), Vec<&PlanRow>> {
    let order = |s: &str| super::SUITES.iter().position(|x| x.0 == s).unwrap_or(99);
    let mut g: BTreeMap<(usize, String), Vec<&PlanRow>> = BTreeMap::new();
    for r in &run.rows {
        g.entry((order(&r.suite), format!("{} / {}", r.suite, r.rule)))
            .or_default()
            .push(r);
    }
    g
}

fn table(run: &Run, fd: &BTreeMap<String, f64>) -> String {
    let mut s = String::from(
        "| suite / rule | plans | min | avg | max | p50 | p95 | prefill | banks | decode | in / out tokens | success | FD lama-first avg |\n| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for ((_, name), rows) in groups(run) {
        let t: Vec<f64> = rows.iter().map(|r| r.total_s).collect();
        let [lo, avg, hi, p50, p95] = stats(&t);
        let ms = |x: f64| format!("{:.1}", x * 1e3);
        let fds: Vec<f64> = rows
            .iter()
            .filter_map(|r| fd.get(&r.problem).copied())
            .collect();
        let fd_cell = if fds.is_empty() {
            "-".to_string()
        } else {
            format!(
                "{} ms ({} of {})",
                ms(stats(&fds)[1]),
                fds.len(),
                rows.len()
            )
        };
        let _ = writeln!(
            s,
            "| {name} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.0} / {:.1} | {:.0} % | {fd_cell} |",
            rows.len(),
            ms(lo),
            ms(avg),
            ms(hi),
            ms(p50),
            ms(p95),
            ms(mean(&rows, |r| r.prefill_s)),
            ms(mean(&rows, |r| r.reconstruct_s)),
            ms(mean(&rows, |r| r.decode_s)),
            mean(&rows, |r| r.in_tokens as f64),
            mean(&rows, |r| r.out_tokens as f64),
            100.0 * mean(&rows, |r| r.success as u8 as f64),
        );
    }
    s
}

/// Checks against the CPU path, when the run made them.
fn checks(run: &Run) -> Option<String> {
    let c: Vec<&PlanRow> = run
        .rows
        .iter()
        .filter(|r| r.same_plan_as_cpu.is_some())
        .collect();
    if c.is_empty() {
        return None;
    }
    let same = c
        .iter()
        .filter(|r| r.same_plan_as_cpu == Some(true))
        .count();
    let first = c
        .iter()
        .filter(|r| r.same_first_token == Some(true))
        .count();
    let max = c
        .iter()
        .filter_map(|r| r.logits_max_abs)
        .fold(0f32, f32::max);
    let rel = c
        .iter()
        .filter_map(|r| r.logits_rel_norm)
        .fold(0f32, f32::max);
    let range = c
        .iter()
        .filter_map(|r| r.logits_range)
        .fold(f32::INFINITY, f32::min);
    Some(format!(
        "against the CPU path (greedy, {} problems): same plan {same}, same first token {first}; first plan logits: max |Δ| {max:.3} (smallest logit range {range:.1}), max ‖Δ‖/‖cpu‖ {rel:.4}",
        c.len()
    ))
}

pub fn summary(run: &Run) {
    eprintln!(
        "\n{} · {} · peak RSS {:.0} MB{}\n{}",
        run.machine,
        run.device,
        run.peak_rss_mb,
        run.device_memory_mb.map_or(String::new(), |m| format!(
            " · device memory in use: {:.0} MB before loading, {m:.0} MB peak",
            run.device_baseline_mb.unwrap_or(0.0)
        )),
        table(run, &BTreeMap::new())
    );
    if let Some(c) = checks(run) {
        eprintln!("{c}");
    }
}

/// Fast Downward lama-first wall time per problem (relative path) from bench/planner.
fn fast_downward(root: &Path) -> BTreeMap<String, f64> {
    let path = root.join("bench/results/planner.json");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return BTreeMap::new();
    };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else {
        return BTreeMap::new();
    };
    let mut out = BTreeMap::new();
    for p in v["problems"].as_array().into_iter().flatten() {
        let (Some(name), Some(w)) = (p["problem"].as_str(), p["fd_lama"]["wall_s"].as_f64()) else {
            continue;
        };
        if p["fd_lama"]["rc"].as_i64() == Some(0) {
            // planner.json names problems "minecraft_test/x.pddl"; ours carry the folder.
            let key = if name.starts_with("virtualhome/") {
                name.replacen("virtualhome/", "virtualhome/problem_pddl/", 1)
            } else {
                format!("pddlgym/{name}")
            };
            out.insert(key, w);
        }
    }
    out
}

pub fn render(files: &[PathBuf]) -> Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let fd = fast_downward(root);
    let mut runs = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(f).with_context(|| f.display().to_string())?;
        let run: Run = serde_json::from_str(&text).with_context(|| f.display().to_string())?;
        runs.push((f.clone(), run));
    }
    let mut md = String::from(
        "# Per-plan latency (bench/device)\n\nWritten by `cargo bench --bench device -- --render FILES` from the recorded runs below; \
         each run by `cargo bench --bench device -- --device DEV --out FILE` (see bench/README.md). \
         Latency is wall time per plan: prefill (the task prompt after the cached domain prefix, with the memory write), \
         banks (reconstruction of R+ and R-; contrastive only) and decode. Times in ms. \
         FD lama-first: Fast Downward's wall time on the same problem (process start and translation included) from \
         bench/results/planner.json, where it solved it.\n\n",
    );
    md += "| device | avg plan latency | memory |\n| --- | ---: | --- |\n";
    for (name, s, mem) in PAPER {
        let _ = writeln!(md, "| {name} | {:.0} ms | {mem} |", s * 1e3);
    }
    for (f, run) in &runs {
        // The run's suites in first-seen order (its rows go rule by rule, suite by suite).
        let mut suites: Vec<&str> = Vec::new();
        for r in &run.rows {
            if !suites.contains(&r.suite.as_str()) {
                suites.push(&r.suite);
            }
        }
        let file = f
            .file_name()
            .map_or(String::new(), |n| n.to_string_lossy().into_owned());
        for rule in ["greedy", "contrastive"] {
            let t: Vec<f64> = run
                .rows
                .iter()
                .filter(|r| r.rule == rule)
                .map(|r| r.total_s)
                .collect();
            if t.is_empty() {
                continue;
            }
            let mem = match run.device_memory_mb {
                Some(m) => format!(
                    "{m:.0} MB device in use at peak ({:.0} MB before loading: CUDA context); {:.0} MB host RSS",
                    run.device_baseline_mb.unwrap_or(0.0),
                    run.peak_rss_mb
                ),
                None => format!("{:.0} MB peak RSS", run.peak_rss_mb),
            };
            let _ = writeln!(
                md,
                "| nesypr, {}, {}, {} ({rule}; `{file}`) | {:.1} ms | {mem} |",
                run.device,
                run.machine,
                suites.join(", "),
                stats(&t)[1] * 1e3
            );
        }
    }
    md += "\n![per-plan latency](plan.svg)\n";
    for (f, run) in &runs {
        let _ = write!(
            md,
            "\n## {} — {}\n\n`{}`: {}, commit {}, {}, load average at start {}; {}; bundle {}; load {:.1} s.\n\n{}",
            run.device,
            run.machine,
            f.file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default(),
            run.machine,
            run.commit,
            run.date,
            run.load_average_at_start,
            run.settings,
            run.bundle,
            run.load_s,
            table(run, &fd),
        );
        if let Some(c) = checks(run) {
            let _ = writeln!(md, "\n{c}.");
        }
    }
    let out = root.join("bench/results");
    std::fs::write(out.join("plan.md"), md)?;
    plot(&runs, &out.join("plan.svg"))?;
    eprintln!("wrote {}/plan.md and plan.svg", out.display());
    Ok(())
}

/// Average plan latency per run and rule beside the paper's devices (log scale).
fn plot(runs: &[(PathBuf, Run)], path: &Path) -> Result<()> {
    let mut bars: Vec<(String, f64)> = PAPER.iter().map(|(n, s, _)| (n.to_string(), *s)).collect();
    for (_, run) in runs {
        for rule in ["greedy", "contrastive"] {
            let t: Vec<f64> = run
                .rows
                .iter()
                .filter(|r| r.rule == rule)
                .map(|r| r.total_s)
                .collect();
            if !t.is_empty() {
                bars.push((format!("{} {rule}", run.device), stats(&t)[1]));
            }
        }
    }
    let root = SVGBackend::new(path, (900, 120 + 40 * bars.len() as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let lo = bars.iter().map(|b| b.1).fold(f64::INFINITY, f64::min) / 2.0;
    let hi = bars.iter().map(|b| b.1).fold(0.0, f64::max) * 2.0;
    let n = bars.len();
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "average latency per plan (s, log scale)",
            ("sans-serif", 20),
        )
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(330)
        .build_cartesian_2d((lo..hi).log_scale(), (0..n).into_segmented())?;
    let labels: Vec<String> = bars.iter().map(|b| b.0.clone()).collect();
    chart
        .configure_mesh()
        .disable_y_mesh()
        .y_labels(n)
        .y_label_formatter(&|y| match y {
            SegmentValue::CenterOf(i) => labels.get(*i).cloned().unwrap_or_default(),
            _ => String::new(),
        })
        .draw()?;
    chart.draw_series(bars.iter().enumerate().map(|(i, (name, v))| {
        let color = if name.starts_with("paper") {
            RGBColor(150, 150, 150)
        } else {
            RGBColor(40, 100, 180)
        };
        Rectangle::new(
            [
                (lo, SegmentValue::Exact(i)),
                (*v, SegmentValue::Exact(i + 1)),
            ],
            color.filled(),
        )
    }))?;
    root.present()?;
    Ok(())
}
