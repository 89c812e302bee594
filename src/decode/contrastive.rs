//! Contrastive planning, the paper's Eq. 11-13: from the next-token logits of the R+
//! branch (p+) and of the R- branch (p-), the plausibility head
//! V_head = {x : p+(x) ≥ ϑ·max p+}, the score S(x) = log p+(x) − log p-(x) on V_head, and
//! p_CP = softmax(S)·Σ_{V_head} p+ on V_head, p+ elsewhere.
//!
//! Greedy decoding takes argmax p_CP. That argmax always lies in V_head (a token outside
//! has p+ < ϑ·max p+, while the best token of V_head has p_CP ≥ (Σ_head p+)/|V_head| ≥
//! ϑ·max p+, each member having p+ ≥ ϑ·max p+), and on V_head p_CP is increasing in S,
//! and S(x) = (l+(x) − l-(x)) − (lse+ − lse-) for logits l± with log-sum-exp lse±. So
//! [`choose`] is argmax over {x : l+(x) ≥ max l+ + ln ϑ} of l+(x) − l-(x): two passes over
//! the logits, no exponential, no allocation. [`p_cp`] computes the whole distribution
//! (tests and tools); `choose` equals its argmax (tested).

/// The paper's truncation threshold ϑ.
pub const THETA: f32 = 0.1;

/// Logits that admit no choice.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ContrastiveError {
    #[error("contrastive decoding: the branches' logits have lengths {plus} and {minus}")]
    Lengths { plus: usize, minus: usize },
    #[error("contrastive decoding: no token has a finite p+ logit (all masked or NaN)")]
    Empty,
    #[error("contrastive decoding: ϑ = {0} is not in (0, 1]")]
    Theta(f32),
}

/// The largest finite logit of `l` (NaN and −∞ are never the max).
fn max_finite(l: &[f32]) -> Option<f32> {
    l.iter()
        .copied()
        .filter(|x| x.is_finite())
        .fold(None, |m, x| Some(m.map_or(x, |m: f32| m.max(x))))
}

fn check(plus: &[f32], minus: &[f32], theta: f32) -> Result<f32, ContrastiveError> {
    if plus.len() != minus.len() {
        return Err(ContrastiveError::Lengths {
            plus: plus.len(),
            minus: minus.len(),
        });
    }
    if !(theta > 0.0 && theta <= 1.0) {
        return Err(ContrastiveError::Theta(theta));
    }
    max_finite(plus).ok_or(ContrastiveError::Empty)
}

/// The greedy token of p_CP for logits `plus` (R+ branch) and `minus` (R- branch) with
/// threshold `theta`: argmax over V_head of l+ − l-; among equal scores, the larger p+
/// (then the first). A head token whose p- logit is −∞ (p- = 0) scores +∞.
///
/// The tie rule matters when the branches agree: with equal logits S is 0 on the whole
/// head, p_CP is uniform there, and the paper leaves the choice open; taking the most
/// likely token under p+ makes contrastive planning with R+ = R- exactly greedy decoding.
pub fn choose(plus: &[f32], minus: &[f32], theta: f32) -> Result<u32, ContrastiveError> {
    let top = check(plus, minus, theta)?;
    let cut = top + theta.ln();
    // (token, score, its l+, found)
    let mut best = (0u32, f32::NEG_INFINITY, f32::NEG_INFINITY, false);
    for (i, (&lp, &lm)) in plus.iter().zip(minus).enumerate() {
        // `lp >= cut` is false for NaN, so NaN logits are never in the head.
        if lp >= cut && lp.is_finite() {
            let s = if lm.is_nan() {
                f32::NEG_INFINITY
            } else {
                lp - lm
            };
            if !best.3 || s > best.1 || (s == best.1 && lp > best.2) {
                best = (i as u32, s, lp, true);
            }
        }
    }
    Ok(best.0)
}

/// log Σ exp(l) over the finite entries of `l` whose max is `top`.
fn log_sum_exp(l: &[f32], top: f32) -> f64 {
    let s: f64 = l
        .iter()
        .filter(|x| x.is_finite())
        .map(|&x| f64::from(x - top).exp())
        .sum();
    f64::from(top) + s.ln()
}

/// Writes p_CP of Eq. 13 into `out` (same length as the logits). Masked (−∞) and NaN
/// logits have probability 0. A head token with p- = 0 has S = +∞: such tokens then share
/// the head's mass equally (the limit of softmax). For tests and tools: decoding uses
/// [`choose`].
pub fn p_cp(
    plus: &[f32],
    minus: &[f32],
    theta: f32,
    out: &mut [f32],
) -> Result<(), ContrastiveError> {
    let top = check(plus, minus, theta)?;
    if out.len() != plus.len() {
        return Err(ContrastiveError::Lengths {
            plus: plus.len(),
            minus: out.len(),
        });
    }
    let lse_p = log_sum_exp(plus, top);
    let lse_m = max_finite(minus).map(|m| log_sum_exp(minus, m));
    let cut = top + theta.ln();
    let in_head = |lp: f32| lp >= cut && lp.is_finite();
    // Scores on the head; p+ elsewhere.
    let mut mass = 0.0f64;
    let mut s_max = f64::NEG_INFINITY;
    for ((o, &lp), &lm) in out.iter_mut().zip(plus).zip(minus) {
        let logp = if lp.is_finite() {
            f64::from(lp) - lse_p
        } else {
            f64::NEG_INFINITY
        };
        if in_head(lp) {
            mass += logp.exp();
            let logm = match lse_m {
                Some(l) if lm.is_finite() => f64::from(lm) - l,
                _ => f64::NEG_INFINITY,
            };
            let s = logp - logm;
            s_max = s_max.max(s);
            *o = s as f32;
        } else {
            *o = logp.exp() as f32;
        }
    }
    // softmax(S) over the head, times the head's p+ mass.
    let weight = |s: f32| -> f64 {
        if s_max == f64::INFINITY {
            if s == f32::INFINITY { 1.0 } else { 0.0 }
        } else {
            (f64::from(s) - s_max).exp()
        }
    };
    let z: f64 = plus
        .iter()
        .zip(out.iter())
        .filter(|(lp, _)| in_head(**lp))
        .map(|(_, &s)| weight(s))
        .sum();
    for (o, &lp) in out.iter_mut().zip(plus) {
        if in_head(lp) {
            *o = (weight(*o) / z * mass) as f32;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::generate::argmax;
    use proptest::prelude::*;

    fn softmax(l: &[f32]) -> Vec<f64> {
        let top = max_finite(l).unwrap();
        let z = log_sum_exp(l, top);
        l.iter()
            .map(|&x| {
                if x.is_finite() {
                    (f64::from(x) - z).exp()
                } else {
                    0.0
                }
            })
            .collect()
    }

    fn rows() -> impl Strategy<Value = (Vec<f32>, Vec<f32>)> {
        (2usize..300).prop_flat_map(|n| {
            let cell = prop_oneof![
                8 => -12.0f32..12.0,
                1 => Just(f32::NEG_INFINITY),
            ];
            (
                proptest::collection::vec(cell.clone(), n),
                proptest::collection::vec(-12.0f32..12.0, n),
            )
        })
    }

    proptest! {
        #[test]
        fn p_cp_sums_to_one_and_is_p_plus_outside_the_head(
            (mut plus, minus) in rows(),
            theta in 0.01f32..1.0,
        ) {
            plus[0] = plus[0].max(-12.0); // at least one finite logit
            let mut out = vec![0.0; plus.len()];
            p_cp(&plus, &minus, theta, &mut out).unwrap();
            let pp = softmax(&plus);
            let top = pp.iter().cloned().fold(0.0, f64::max);
            let sum: f64 = out.iter().map(|&x| f64::from(x)).sum();
            prop_assert!((sum - 1.0).abs() < 1e-4, "sum {sum}");
            let mut head_mass = (0.0, 0.0);
            for (i, &p) in pp.iter().enumerate() {
                // Head membership is decided on logits; skip tokens within rounding of
                // the cut.
                let margin = (p - theta as f64 * top).abs();
                if margin < 1e-6 * top { continue; }
                if p < theta as f64 * top {
                    prop_assert!((f64::from(out[i]) - p).abs() < 1e-6, "token {i}: {} vs {p}", out[i]);
                } else {
                    head_mass.0 += p;
                    head_mass.1 += f64::from(out[i]);
                }
            }
            prop_assert!((head_mass.0 - head_mass.1).abs() < 1e-4);
        }

        #[test]
        fn choose_is_the_argmax_of_p_cp((mut plus, minus) in rows(), theta in 0.01f32..1.0) {
            plus[0] = plus[0].max(-12.0);
            let mut out = vec![0.0; plus.len()];
            p_cp(&plus, &minus, theta, &mut out).unwrap();
            let c = choose(&plus, &minus, theta).unwrap() as usize;
            let a = argmax(&out).unwrap() as usize;
            // Equal up to f32 ties.
            prop_assert!(c == a || (out[c] - out[a]).abs() <= 1e-6 * out[a], "{c} vs {a}");
        }

        #[test]
        fn equal_branches_choose_the_greedy_token((mut plus, _m) in rows(), theta in 0.01f32..1.0) {
            plus[0] = plus[0].max(-12.0);
            // S = 0 on the head, so p_CP is uniform there; the tie goes to the larger
            // p+, so contrastive planning over equal branches is greedy decoding.
            let c = choose(&plus, &plus, theta).unwrap();
            prop_assert_eq!(Some(c), argmax(&plus));
        }
    }

    #[test]
    fn the_branch_that_dislikes_a_token_moves_the_choice() {
        // p+ prefers token 0 slightly; p- likes token 0 much more than token 1.
        let plus = [2.0, 1.9, -5.0];
        let minus = [4.0, 0.0, -5.0];
        assert_eq!(argmax(&plus), Some(0));
        assert_eq!(choose(&plus, &minus, THETA), Ok(1));
        // Token 2 is outside the head whatever p- says.
        let minus = [4.0, 4.0, -50.0];
        assert_ne!(choose(&plus, &minus, THETA), Ok(2));
    }

    #[test]
    fn bad_rows_are_errors() {
        assert_eq!(
            choose(&[1.0], &[1.0, 2.0], THETA),
            Err(ContrastiveError::Lengths { plus: 1, minus: 2 })
        );
        let masked = [f32::NEG_INFINITY, f32::NAN];
        assert_eq!(
            choose(&masked, &[0.0, 0.0], THETA),
            Err(ContrastiveError::Empty)
        );
        assert_eq!(
            choose(&[1.0], &[1.0], 0.0),
            Err(ContrastiveError::Theta(0.0))
        );
        let mut out = [0.0; 1];
        assert_eq!(
            p_cp(&[1.0], &[1.0], 1.5, &mut out),
            Err(ContrastiveError::Theta(1.5))
        );
    }

    #[test]
    fn a_head_token_impossible_under_p_minus_takes_the_head_mass() {
        let plus = [1.0, 1.0, -10.0];
        let minus = [0.0, f32::NEG_INFINITY, 0.0];
        let mut out = [0.0; 3];
        p_cp(&plus, &minus, THETA, &mut out).unwrap();
        assert_eq!(choose(&plus, &minus, THETA), Ok(1));
        assert!(out[0] == 0.0 && out[1] > 0.99 && out[2] > 0.0);
    }
}
