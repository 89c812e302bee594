//! The paper's metrics as pure functions of recorded task outcomes.
//!
//! Per task sequence: CSR, CGC and Exe exactly as `nesypr score` computes them
//! ([`SplitScore`]: % of tasks solved, per-task share of the goal's top-level conjuncts
//! met, per-task share of emitted actions that executed, each averaged over tasks), and
//! SPL (Anderson et al. 2018): the mean over tasks of `S · l / max(p, l)`, with `S` the
//! success, `l` the optimal plan length (our A*/LM-cut) and `p` the number of actions the
//! agent emitted. Reported as a fraction in [0, 1], as the paper does.
//!
//! For the continual-adaptation analysis (the paper's Table 4) a sequence is cut into
//! phases; after each phase the tasks met so far are re-evaluated with the procedures
//! retained at that point (no feedback during re-evaluation). With `z(i)` the success of
//! task `i` with empty banks, `o(i)` its success when first met in the stream and
//! `r_k(i)` at the re-evaluation after phase `k`, over the tasks met by phase `k`:
//! SR = mean r_k; FWT = mean (o − z) (what procedures acquired on earlier tasks did for
//! tasks not yet met); BWT = mean (r_k − o) (what later procedures did for earlier
//! tasks); FR = share of the tasks with o = 1 that now fail; RR = share of the tasks
//! with o = 0 that now succeed. All in %. An agent that does not adapt scores 0 on all four.

use serde::{Deserialize, Serialize};

use crate::train::score::{ProblemScore, SplitScore};

/// One task's outcome in a sequence.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TaskRecord {
    #[serde(flatten)]
    pub score: ProblemScore,
    /// The optimal plan length (`None`: unknown).
    pub optimal: Option<usize>,
    /// The agent's planning time for the task, seconds (every step's, closed-loop).
    pub seconds: f64,
    pub tokens_in: usize,
    pub tokens_out: usize,
    /// Observation facts removed before the agent saw the task.
    #[serde(default)]
    pub dropped: usize,
}

/// The sequence's tasks as `nesypr score` sees them.
fn split(records: &[TaskRecord]) -> SplitScore {
    SplitScore {
        problems: records.iter().map(|r| r.score.clone()).collect(),
        unsolvable: Vec::new(),
    }
}

/// CSR, %.
pub fn csr(records: &[TaskRecord]) -> f64 {
    split(records).csr()
}

/// CGC, %.
pub fn cgc(records: &[TaskRecord]) -> f64 {
    split(records).cgc()
}

/// Exe, %.
pub fn exe(records: &[TaskRecord]) -> f64 {
    split(records).exe()
}

/// SPL in [0, 1]; a task without a known optimal length counts as 0.
pub fn spl(records: &[TaskRecord]) -> f64 {
    if records.is_empty() {
        return 0.0;
    }
    let sum: f64 = records
        .iter()
        .map(|r| match (r.score.success, r.optimal) {
            (true, Some(l)) => {
                let p = r.score.steps.max(l);
                if p == 0 { 1.0 } else { l as f64 / p as f64 }
            }
            _ => 0.0,
        })
        .sum();
    sum / records.len() as f64
}

/// Mean planning time per task, seconds.
pub fn latency(records: &[TaskRecord]) -> f64 {
    if records.is_empty() {
        return 0.0;
    }
    records.iter().map(|r| r.seconds).sum::<f64>() / records.len() as f64
}

/// The four sequence metrics and the mean latency of one stream.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq)]
pub struct Metrics {
    pub csr: f64,
    pub cgc: f64,
    pub exe: f64,
    pub spl: f64,
    pub latency_s: f64,
}

impl Metrics {
    pub fn of(records: &[TaskRecord]) -> Self {
        Metrics {
            csr: csr(records),
            cgc: cgc(records),
            exe: exe(records),
            spl: spl(records),
            latency_s: latency(records),
        }
    }
}

/// Mean and sample standard deviation (n − 1; 0 for fewer than two values).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
    pub n: usize,
}

impl MeanStd {
    pub fn of(xs: &[f64]) -> Self {
        let n = xs.len();
        if n == 0 {
            return MeanStd::default();
        }
        let mean = xs.iter().sum::<f64>() / n as f64;
        let std = if n < 2 {
            0.0
        } else {
            (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        };
        MeanStd { mean, std, n }
    }
}

/// CSR (%) of the tasks met by the end of each of `phases` equal phases of a stream (the
/// last phases take the remainder): the curve the CSR plot draws.
pub fn csr_by_phase(records: &[TaskRecord], phases: usize) -> Vec<f64> {
    phase_ends(records.len(), phases)
        .into_iter()
        .map(|end| csr(&records[..end]))
        .collect()
}

/// The number of tasks met by the end of each phase: `n` tasks in `phases` phases as
/// equal as can be (phases beyond `n` are dropped).
pub fn phase_ends(n: usize, phases: usize) -> Vec<usize> {
    let p = phases.clamp(1, n.max(1));
    let mut ends: Vec<usize> = (1..=p).map(|k| k * n / p).collect();
    ends.dedup();
    ends.retain(|&e| e > 0);
    ends
}

/// Table 4's metrics after one phase.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq)]
pub struct PhaseMetrics {
    pub phase: usize,
    pub tasks: usize,
    pub sr: f64,
    pub fwt: f64,
    pub bwt: f64,
    pub fr: f64,
    pub rr: f64,
}

/// Why continual metrics could not be computed.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ContinualError {
    #[error("zero-shot and online results cover {zero} and {online} tasks: they must agree")]
    Lengths { zero: usize, online: usize },
    #[error("re-evaluation after phase {phase} covers {got} tasks, {want} expected")]
    Reeval {
        phase: usize,
        got: usize,
        want: usize,
    },
}

/// Table 4's metrics for every phase; `reeval[k]` holds the re-evaluated successes of the
/// first `ends[k]` tasks after phase `k` (see the module doc).
pub fn continual(
    zero: &[bool],
    online: &[bool],
    ends: &[usize],
    reeval: &[Vec<bool>],
) -> Result<Vec<PhaseMetrics>, ContinualError> {
    if zero.len() != online.len() {
        return Err(ContinualError::Lengths {
            zero: zero.len(),
            online: online.len(),
        });
    }
    let pct = |num: usize, den: usize| {
        if den == 0 {
            0.0
        } else {
            100.0 * num as f64 / den as f64
        }
    };
    let b = |x: bool| x as i64;
    let mut out = Vec::with_capacity(ends.len());
    for (k, (&n, r)) in ends.iter().zip(reeval).enumerate() {
        if r.len() != n || n > online.len() {
            return Err(ContinualError::Reeval {
                phase: k + 1,
                got: r.len(),
                want: n,
            });
        }
        let (o, z) = (&online[..n], &zero[..n]);
        let fwt: i64 = o.iter().zip(z).map(|(&o, &z)| b(o) - b(z)).sum();
        let bwt: i64 = r.iter().zip(o).map(|(&r, &o)| b(r) - b(o)).sum();
        let solved = o.iter().filter(|&&x| x).count();
        let forgot = r.iter().zip(o).filter(|&(&r, &o)| o && !r).count();
        let recovered = r.iter().zip(o).filter(|&(&r, &o)| !o && r).count();
        out.push(PhaseMetrics {
            phase: k + 1,
            tasks: n,
            sr: pct(r.iter().filter(|&&x| x).count(), n),
            fwt: 100.0 * fwt as f64 / n.max(1) as f64,
            bwt: 100.0 * bwt as f64 / n.max(1) as f64,
            fr: pct(forgot, solved),
            rr: pct(recovered, n - solved),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(success: bool, goals_met: usize, goals: usize, steps: usize, exe: usize) -> TaskRecord {
        TaskRecord {
            score: ProblemScore {
                problem: "p".into(),
                success,
                goals_met,
                goals,
                steps,
                executable: exe,
                plan: String::new(),
            },
            optimal: Some(2),
            seconds: 1.0,
            tokens_in: 0,
            tokens_out: 0,
            dropped: 0,
        }
    }

    #[test]
    fn sequence_metrics_on_hand_made_cases() {
        // Solved optimally; solved in 4 steps (optimal 2); half the goals, 1 of 4 executable;
        // an empty plan.
        let r = [
            rec(true, 2, 2, 2, 2),
            rec(true, 1, 1, 4, 4),
            rec(false, 1, 2, 4, 1),
            rec(false, 0, 3, 0, 0),
        ];
        assert_eq!(csr(&r), 50.0);
        assert_eq!(cgc(&r), 100.0 * (1.0 + 1.0 + 0.5 + 0.0) / 4.0);
        assert_eq!(exe(&r), 100.0 * (1.0 + 1.0 + 0.25 + 0.0) / 4.0);
        assert_eq!(spl(&r), (1.0 + 0.5) / 4.0);
        // A success shorter than the "optimal" length (a wrong cache) is capped at 1, and a
        // task whose goal already holds (l = 0, p = 0) scores 1.
        let mut short = rec(true, 1, 1, 1, 1);
        assert_eq!(spl(std::slice::from_ref(&short)), 1.0);
        short.optimal = Some(0);
        short.score.steps = 0;
        assert_eq!(spl(&[short.clone()]), 1.0);
        short.optimal = None;
        assert_eq!(spl(&[short]), 0.0, "no optimal length: no SPL credit");
        assert_eq!(Metrics::of(&[]), Metrics::default());
    }

    #[test]
    fn mean_std_and_phases() {
        let m = MeanStd::of(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(m.mean, 2.5);
        assert!((m.std - 1.2909944).abs() < 1e-6);
        assert_eq!(MeanStd::of(&[5.0]).std, 0.0);
        assert_eq!(
            phase_ends(30, 15),
            (1..=15).map(|k| 2 * k).collect::<Vec<_>>()
        );
        assert_eq!(phase_ends(7, 3), vec![2, 4, 7]);
        assert_eq!(phase_ends(3, 15), vec![1, 2, 3]);
        let r = [
            rec(true, 1, 1, 2, 2),
            rec(false, 0, 1, 1, 0),
            rec(true, 1, 1, 2, 2),
        ];
        assert_eq!(csr_by_phase(&r, 3), vec![100.0, 50.0, 200.0 / 3.0]);
    }

    #[test]
    fn continual_metrics_on_hand_made_cases() {
        // A non-adaptive agent: every pass gives the same result → all transfer metrics 0.
        let s = [true, false, true, false];
        let same = continual(&s, &s, &[2, 4], &[s[..2].to_vec(), s.to_vec()]).unwrap();
        for p in &same {
            assert_eq!((p.fwt, p.bwt, p.fr, p.rr), (0.0, 0.0, 0.0, 0.0));
        }
        assert_eq!(same[1].sr, 50.0);

        // Zero-shot solves task 0 only; online solves 1 and 2 (lost 0); after phase 2 the
        // re-evaluation solves 0, 1, 3 (forgot 2, recovered 0 and 3).
        let zero = [true, false, false, false];
        let online = [false, true, true, false];
        let ends = [2, 4];
        let reeval = vec![vec![false, true], vec![true, true, false, true]];
        let m = continual(&zero, &online, &ends, &reeval).unwrap();
        assert_eq!(m[0].fwt, 0.0); // (0-1) + (1-0) over 2
        assert_eq!(m[0].bwt, 0.0);
        assert_eq!(m[1].fwt, 25.0); // -1 + 1 + 1 + 0 over 4
        assert_eq!(m[1].bwt, 25.0); // +1 + 0 - 1 + 1 over 4
        assert_eq!(m[1].fr, 50.0); // 1 of the 2 solved online
        assert_eq!(m[1].rr, 100.0); // 2 of the 2 failed online
        assert_eq!(m[1].sr, 75.0);

        assert_eq!(
            continual(&zero, &online[..3], &ends, &reeval),
            Err(ContinualError::Lengths { zero: 4, online: 3 })
        );
        assert!(matches!(
            continual(&zero, &online, &ends, &[vec![true]]),
            Err(ContinualError::Reeval { phase: 1, .. })
        ));
    }
}
