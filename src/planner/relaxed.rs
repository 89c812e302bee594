//! The delete relaxation of a `GroundTask`, compiled once per task into flat arrays for
//! the relaxed heuristics (h_add/h_FF, h_max, LM-cut).
//!
//! A *piece* is a relaxed STRIPS operator: a set of precondition facts and a set of added
//! facts. Each grounded operator becomes one piece per disjunct of its precondition (its
//! unconditional adds), and one piece per (precondition disjunct, effect-condition
//! disjunct) pair of each conditional effect, as Fast Downward's relaxation does for
//! conditional effects. A fact that some condition needs to be false gets a *negated
//! fact* `¬f`, true in a state where `f` is false and added by every operator that deletes
//! `f`, as Fast Downward's binary SAS+ variables do: without it the relaxation would not
//! see that `(not (on x))` costs a `switch_off`, and greedy search would sit on large
//! plateaus (VirtualHome). A disjunction whose normal form would exceed `MAX_DISJUNCTS` is replaced by the facts
//! every disjunct needs, which is weaker but still a relaxation, so that dead ends found
//! by the heuristics are real and A* stays optimal.
//!
//! All pieces of one operator share that operator's cost: LM-cut lowers the shared cost
//! once per cut, which keeps it admissible with conditional effects and disjunctions
//! (every relaxed plan of the real task maps to pieces of the same operators).
//!
//! Besides negated facts, two kinds of auxiliary facts exist: `TRUE`, in every state, the precondition of pieces
//! that need nothing; and one fact per goal conjunct plus the single goal fact `goal`,
//! reached by zero-cost goal pieces, so that every heuristic aims at one fact.

use crate::pddl::{Cond, Condition, GroundTask};

/// The most disjuncts a relaxed condition keeps before it falls back to the facts that
/// all of them share.
const MAX_DISJUNCTS: usize = 16;

/// `Piece::op` of a goal piece (no operator behind it).
pub const NO_OP: u32 = u32::MAX;

/// A relaxed operator: `pre` and `add` index `RelaxedTask::facts_of`.
#[derive(Debug, Clone)]
pub struct Piece {
    pub pre: (u32, u32),
    pub add: (u32, u32),
    /// The grounded operator this piece comes from, or `NO_OP` for a goal piece.
    pub op: u32,
}

/// The delete relaxation in compressed sparse rows.
#[derive(Debug, Clone)]
pub struct RelaxedTask {
    /// Task facts, then negated facts, then `TRUE`, then one fact per goal conjunct,
    /// then `goal`.
    pub num_facts: usize,
    /// (task fact, its negated fact): the negated fact holds where the task fact does not.
    pub negated: Vec<(u32, u32)>,
    /// The always-true auxiliary fact.
    pub true_fact: u32,
    /// The fact every heuristic estimates the cost of.
    pub goal: u32,
    pub pieces: Vec<Piece>,
    /// Fact lists of pieces (`Piece::pre`, `Piece::add` are ranges in it).
    facts_of: Vec<u32>,
    /// Pieces that have fact `f` as a precondition: `pre_of[pre_start[f]..pre_start[f+1]]`.
    pre_start: Vec<u32>,
    pre_of: Vec<u32>,
    /// Pieces that add fact `f`, laid out the same way.
    ach_start: Vec<u32>,
    ach_of: Vec<u32>,
    /// The pieces of operator `o` are `op_start[o]..op_start[o + 1]` (goal pieces last).
    op_start: Vec<u32>,
    /// The cost of each grounded operator.
    pub op_cost: Vec<u32>,
}

/// A disjunctive normal form over positive facts: each inner list sorted and unique.
type Dnf = Vec<Vec<u32>>;

/// The facts every disjunct of `c` needs (a sound conjunctive weakening); `neg[f]` is the
/// negated fact of `f`.
fn necessary(c: &Cond, neg: &[u32], out: &mut Vec<u32>) {
    match c {
        Cond::Fact(f) => out.push(*f),
        Cond::NotFact(f) => out.push(neg[*f as usize]),
        Cond::And(v) => v.iter().for_each(|x| necessary(x, neg, out)),
        Cond::Or(v) => {
            let mut common: Option<Vec<u32>> = None;
            for x in v {
                let mut fx = vec![];
                necessary(x, neg, &mut fx);
                fx.sort_unstable();
                fx.dedup();
                common = Some(match common {
                    None => fx,
                    Some(c) => c
                        .into_iter()
                        .filter(|f| fx.binary_search(f).is_ok())
                        .collect(),
                });
            }
            out.extend(common.unwrap_or_default());
        }
    }
}

/// Calls `need` with every fact `c` mentions negatively.
fn negative_facts(c: &Cond, need: &mut impl FnMut(u32)) {
    match c {
        Cond::Fact(_) => {}
        Cond::NotFact(f) => need(*f),
        Cond::And(v) | Cond::Or(v) => v.iter().for_each(|x| negative_facts(x, need)),
    }
}

/// Drops disjuncts that are supersets of another (they add nothing to a relaxation).
fn minimize(mut d: Dnf) -> Dnf {
    d.sort_unstable_by(|a, b| a.len().cmp(&b.len()).then_with(|| a.cmp(b)));
    d.dedup();
    let mut out: Dnf = vec![];
    for x in d {
        let sub = |s: &Vec<u32>| s.iter().all(|f| x.binary_search(f).is_ok());
        if !out.iter().any(sub) {
            out.push(x);
        }
    }
    out
}

fn conjoin(a: &Dnf, b: &Dnf) -> Dnf {
    let mut out = Vec::with_capacity(a.len() * b.len());
    for x in a {
        for y in b {
            let mut z = x.clone();
            z.extend_from_slice(y);
            z.sort_unstable();
            z.dedup();
            out.push(z);
        }
    }
    minimize(out)
}

/// The relaxed DNF of `c`, or the necessary facts as one disjunct when it grows too big.
fn dnf(c: &Cond, neg: &[u32]) -> Dnf {
    let fallback = || {
        let mut v = vec![];
        necessary(c, neg, &mut v);
        v.sort_unstable();
        v.dedup();
        vec![v]
    };
    match c {
        Cond::Fact(f) => vec![vec![*f]],
        Cond::NotFact(f) => vec![vec![neg[*f as usize]]],
        Cond::And(v) => {
            let mut acc: Dnf = vec![vec![]];
            for x in v {
                acc = conjoin(&acc, &dnf(x, neg));
                if acc.len() > MAX_DISJUNCTS {
                    return fallback();
                }
            }
            acc
        }
        Cond::Or(v) => {
            let mut acc = vec![];
            for x in v {
                acc.extend(dnf(x, neg));
            }
            let acc = minimize(acc);
            if acc.len() > MAX_DISJUNCTS {
                fallback()
            } else {
                acc
            }
        }
    }
}

fn condition_dnf(c: &Condition, neg: &[u32]) -> Dnf {
    let mut lits = c.pos.clone();
    lits.extend(c.neg.iter().map(|&f| neg[f as usize]));
    lits.sort_unstable();
    let mut acc: Dnf = vec![lits.clone()];
    for x in &c.complex {
        acc = conjoin(&acc, &dnf(x, neg));
        if acc.len() > MAX_DISJUNCTS {
            let mut v = lits;
            c.complex.iter().for_each(|x| necessary(x, neg, &mut v));
            v.sort_unstable();
            v.dedup();
            return vec![v];
        }
    }
    acc
}

/// Builds the CSR index `start`/`of` from (fact, item) pairs: the items of fact `f` are
/// `of[start[f]..start[f + 1]]`, in the order given.
pub(super) fn csr(
    num_facts: usize,
    pairs: impl Iterator<Item = (u32, u32)> + Clone,
) -> (Vec<u32>, Vec<u32>) {
    let mut start = vec![0u32; num_facts + 1];
    for (f, _) in pairs.clone() {
        start[f as usize + 1] += 1;
    }
    for i in 0..num_facts {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    let mut of = vec![0u32; start[num_facts] as usize];
    for (f, p) in pairs {
        of[fill[f as usize] as usize] = p;
        fill[f as usize] += 1;
    }
    (start, of)
}

impl RelaxedTask {
    /// Compiles the relaxation of the operators of `task` marked in `ops` (the relevant
    /// ones: the others cannot help reach the goal, so they would only cost time).
    pub fn new(task: &GroundTask, ops: &[bool]) -> RelaxedTask {
        let n = task.facts.len() as u32;
        // Negated facts for every fact some condition needs false.
        let mut neg = vec![u32::MAX; n as usize];
        let mut negated = vec![];
        {
            let mut need = |f: u32| {
                if neg[f as usize] == u32::MAX {
                    neg[f as usize] = n + negated.len() as u32;
                    negated.push((f, neg[f as usize]));
                }
            };
            let kept = task.operators.iter().zip(ops).filter(|&(_, &k)| k);
            let conds = kept.flat_map(|(o, _)| {
                std::iter::once(&o.pre).chain(o.cond_effects.iter().map(|ce| &ce.cond))
            });
            for c in conds.chain(&task.goal) {
                c.neg.iter().for_each(|&f| need(f));
                c.complex.iter().for_each(|x| negative_facts(x, &mut need));
            }
        }
        let true_fact = n + negated.len() as u32;
        let first_goal = true_fact + 1;
        let goal = first_goal + task.goal.len() as u32;
        let num_facts = goal as usize + 1;
        let mut facts_of: Vec<u32> = vec![];
        let mut pieces = vec![];
        let mut push = |pre: &[u32], add: &[u32], op: u32, pieces: &mut Vec<Piece>| {
            let s = facts_of.len() as u32;
            if pre.is_empty() {
                facts_of.push(true_fact);
            } else {
                facts_of.extend_from_slice(pre);
            }
            let m = facts_of.len() as u32;
            facts_of.extend_from_slice(add);
            pieces.push(Piece {
                pre: (s, m),
                add: (m, facts_of.len() as u32),
                op,
            });
        };
        // What an effect makes true in the relaxation: its adds and its deletes' negations.
        let gains = |add: &[u32], del: &[u32]| -> Vec<u32> {
            let mut v = add.to_vec();
            v.extend(
                del.iter()
                    .map(|&f| neg[f as usize])
                    .filter(|&x| x != u32::MAX),
            );
            v
        };
        let mut op_start = Vec::with_capacity(task.operators.len() + 1);
        for (i, o) in task.operators.iter().enumerate() {
            op_start.push(pieces.len() as u32);
            if !ops[i] {
                continue;
            }
            let pre = condition_dnf(&o.pre, &neg);
            let add = gains(&o.add, &o.del);
            if !add.is_empty() {
                for d in &pre {
                    push(d, &add, i as u32, &mut pieces);
                }
            }
            for ce in &o.cond_effects {
                let add = gains(&ce.add, &ce.del);
                if add.is_empty() {
                    continue;
                }
                let both = conjoin(&pre, &condition_dnf(&ce.cond, &neg));
                for d in &both {
                    push(d, &add, i as u32, &mut pieces);
                }
            }
        }
        op_start.push(pieces.len() as u32);
        for (j, g) in task.goal.iter().enumerate() {
            for d in condition_dnf(g, &neg) {
                push(&d, &[first_goal + j as u32], NO_OP, &mut pieces);
            }
        }
        let all_goals: Vec<u32> = (first_goal..goal).collect();
        push(&all_goals, &[goal], NO_OP, &mut pieces);

        let pre_pairs = pieces.iter().enumerate().flat_map(|(p, pc)| {
            facts_of[pc.pre.0 as usize..pc.pre.1 as usize]
                .iter()
                .map(move |&f| (f, p as u32))
        });
        let (pre_start, pre_of) = csr(num_facts, pre_pairs);
        let ach_pairs = pieces.iter().enumerate().flat_map(|(p, pc)| {
            facts_of[pc.add.0 as usize..pc.add.1 as usize]
                .iter()
                .map(move |&f| (f, p as u32))
        });
        let (ach_start, ach_of) = csr(num_facts, ach_pairs);
        RelaxedTask {
            num_facts,
            negated,
            true_fact,
            goal,
            pieces,
            facts_of,
            pre_start,
            pre_of,
            ach_start,
            ach_of,
            op_start,
            op_cost: task.operators.iter().map(|o| o.cost).collect(),
        }
    }

    /// The precondition facts of piece `p`.
    #[inline]
    pub fn pre(&self, p: usize) -> &[u32] {
        let (s, e) = self.pieces[p].pre;
        &self.facts_of[s as usize..e as usize]
    }

    /// The facts piece `p` adds.
    #[inline]
    pub fn add(&self, p: usize) -> &[u32] {
        let (s, e) = self.pieces[p].add;
        &self.facts_of[s as usize..e as usize]
    }

    /// The pieces that need fact `f`.
    #[inline]
    pub fn pre_of(&self, f: u32) -> &[u32] {
        &self.pre_of[self.pre_start[f as usize] as usize..self.pre_start[f as usize + 1] as usize]
    }

    /// The pieces that add fact `f`.
    #[inline]
    pub fn achievers(&self, f: u32) -> &[u32] {
        &self.ach_of[self.ach_start[f as usize] as usize..self.ach_start[f as usize + 1] as usize]
    }

    /// The pieces of grounded operator `op` (all of them change cost when its cost does).
    #[inline]
    pub fn pieces_of(&self, op: u32) -> std::ops::Range<usize> {
        self.op_start[op as usize] as usize..self.op_start[op as usize + 1] as usize
    }

    /// The cost of piece `p` under the per-operator costs `costs` (goal pieces cost 0).
    #[inline]
    pub fn piece_cost(&self, p: usize, costs: &[u32]) -> u32 {
        match self.pieces[p].op {
            NO_OP => 0,
            op => costs[op as usize],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dnf_maps_negations_and_drops_supersets() {
        // (a ∧ ¬b) ∨ (a ∧ c) ∨ (a ∧ c ∧ d): ¬b is fact 9, the third disjunct is a superset.
        let neg = [8, 9, 10, 11];
        let c = Cond::Or(vec![
            Cond::And(vec![Cond::Fact(0), Cond::NotFact(1)]),
            Cond::And(vec![Cond::Fact(0), Cond::Fact(2)]),
            Cond::And(vec![Cond::Fact(0), Cond::Fact(2), Cond::Fact(3)]),
        ]);
        assert_eq!(dnf(&c, &neg), vec![vec![0, 2], vec![0, 9]]);
        // (a ∨ b) ∧ (c ∨ d) has four disjuncts.
        let c = Cond::And(vec![
            Cond::Or(vec![Cond::Fact(0), Cond::Fact(1)]),
            Cond::Or(vec![Cond::Fact(2), Cond::Fact(3)]),
        ]);
        assert_eq!(
            dnf(&c, &neg),
            vec![vec![0, 2], vec![0, 3], vec![1, 2], vec![1, 3]]
        );
        assert!(dnf(&Cond::Or(vec![]), &neg).is_empty());
    }

    #[test]
    fn big_disjunctions_fall_back_to_shared_facts() {
        // Five binary disjunctions, each with a shared fact 99: 32 disjuncts > 16.
        let c = Cond::And(
            (0..5)
                .map(|i| {
                    Cond::Or(vec![
                        Cond::And(vec![Cond::Fact(99), Cond::Fact(2 * i)]),
                        Cond::And(vec![Cond::Fact(99), Cond::Fact(2 * i + 1)]),
                    ])
                })
                .collect(),
        );
        assert_eq!(dnf(&c, &[]), vec![vec![99]]);
    }
}
