//! The decoder: turns next-token logits into a plan, greedily. It composes two parts:
//! the decoding constraints of DESIGN.md D5 (`constraint`: none, grammar, applicable) and
//! contrastive planning, the paper's Eq. 11-13 (`contrastive`), and runs them on the
//! backbone over one branch or over the R+ and R- branches as one batch of two (`run`).
//!
//! Order of operations at each step: both branches' logits are masked first, then
//! contrastive planning runs on the masked distributions. Masking first makes V_head the
//! plausible tokens *among the allowed ones* (a disallowed token can neither be chosen nor
//! raise max p+ and so shrink the head to nothing allowed), and renormalizing p+ and p-
//! over the same allowed set keeps S(x) = log p+(x) − log p-(x) a comparison of the two
//! branches on equal terms. The equations and the automaton are in docs/decode.md.

pub mod constraint;
pub mod contrastive;
pub mod draft;
pub mod run;

pub use constraint::{Advance, Automaton, Constraint, ConstraintError, Mode};
pub use contrastive::{ContrastiveError, THETA, choose, p_cp};
pub use draft::Drafter;
pub use run::{Branches, Decoded, Decoder, DeviceBranches, End, Rule};

use std::str::FromStr;

use crate::model::llama::ModelError;

/// Everything that can stop decoding.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    #[error(transparent)]
    Contrastive(#[from] ContrastiveError),
    #[error(transparent)]
    Constraint(#[from] ConstraintError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Device(#[from] crate::model::device::DeviceError),
    #[error("decoding rule {rule:?} needs {need} branch(es), {got} given")]
    Branches { rule: Rule, need: usize, got: usize },
    #[error("logits are all NaN")]
    NaN,
    #[error("ablation '{0}' is unknown ({names})", names = Ablation::NAMES.join(", "))]
    Ablation(String),
}

/// Which runtime procedure a branch reads: R as the memory module composed it, or its
/// reconstruction from M+ (R+) or M- (R-), see `bank::Banks::reconstruct`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Procedure {
    Composed,
    Plus,
    Minus,
}

/// The paper's ablations of contrastive planning (Table "Ablation"), as the branches the
/// caller runs (sequence 0, then 1) and the rule the decoder applies. "w/o the
/// procedure-book" is a switch of the memory module, not of the decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Ablation {
    /// NeSyPr: p+ from R+, p- from R-, contrastive.
    #[default]
    Full,
    /// "w/ M+ only": R+ against the composed R as the counterpart.
    PlusOnly,
    /// "w/ M- only": the composed R against R-.
    MinusOnly,
    /// "w/o CP": greedy on the composed R (banks unused).
    WithoutCp,
    /// "w/o CP, follow M+": greedy on R+.
    FollowPlus,
    /// "w/o CP, follow M-": greedy on R-.
    FollowMinus,
}

impl Ablation {
    pub const NAMES: [&'static str; 6] = [
        "full",
        "plus-only",
        "minus-only",
        "without-cp",
        "follow-plus",
        "follow-minus",
    ];

    /// The procedures of the branches, in sequence order (the p+ branch first).
    pub fn branches(self) -> &'static [Procedure] {
        use Procedure::*;
        match self {
            Ablation::Full => &[Plus, Minus],
            Ablation::PlusOnly => &[Plus, Composed],
            Ablation::MinusOnly => &[Composed, Minus],
            Ablation::WithoutCp => &[Composed],
            Ablation::FollowPlus => &[Plus],
            Ablation::FollowMinus => &[Minus],
        }
    }

    pub fn rule(self) -> Rule {
        match self.branches().len() {
            2 => Rule::Contrastive { theta: THETA },
            _ => Rule::Greedy,
        }
    }
}

impl FromStr for Ablation {
    type Err = DecodeError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        use Ablation::*;
        let all = [
            Full,
            PlusOnly,
            MinusOnly,
            WithoutCp,
            FollowPlus,
            FollowMinus,
        ];
        Self::NAMES
            .iter()
            .position(|&n| n == s)
            .map(|i| all[i])
            .ok_or_else(|| DecodeError::Ablation(s.to_owned()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ablations_name_their_branches_and_rule() {
        for name in Ablation::NAMES {
            let a: Ablation = name.parse().unwrap();
            let n = a.branches().len();
            assert_eq!(
                matches!(a.rule(), Rule::Contrastive { .. }),
                n == 2,
                "{name}"
            );
        }
        assert_eq!(
            Ablation::Full.branches(),
            &[Procedure::Plus, Procedure::Minus]
        );
        assert_eq!(Ablation::PlusOnly.branches()[1], Procedure::Composed);
        assert_eq!(Ablation::MinusOnly.branches()[0], Procedure::Composed);
        assert!("cp".parse::<Ablation>().is_err());
        assert_eq!("grammar".parse::<Mode>().unwrap(), Mode::Grammar);
        assert!("x".parse::<Mode>().is_err());
    }
}
