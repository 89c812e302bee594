//! Heuristics: one interface, four estimators on the delete relaxation (`relaxed`).
//!
//! - `Blind`: 0 in goal states, else the cheapest operator cost (admissible, no guidance).
//! - `Hmax`: the cost of the costliest fact on the cheapest relaxed path (admissible).
//! - `Ff`: h_add's best supporters, then the cost of the relaxed plan they form (FF);
//!   its operators applicable in the state are the *preferred operators*.
//! - `LmCut`: landmark-cut, sums of disjunctive action landmarks found by h_max cuts
//!   (admissible, what Fast Downward's `astar(lmcut())` uses).
//!
//! Each returns `None` for a state from which the goal is unreachable even in the
//! relaxation: a proven dead end, so searches can prune it and still prove
//! unsolvability.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use super::relaxed::{NO_OP, RelaxedTask};
use super::relevance::Relevance;
use crate::pddl::{GroundTask, State};

/// An unreached fact or an unfinished sum.
const INF: u32 = u32::MAX;

/// A heap key ordered by cost, then by fact.
#[inline]
fn key(cost: u32, fact: u32) -> Reverse<u64> {
    Reverse((cost as u64) << 32 | fact as u64)
}

/// A state evaluator. `preferred` is cleared and receives the preferred operators (by
/// index, ascending) when the heuristic computes them.
pub trait Heuristic {
    fn evaluate(&mut self, task: &GroundTask, s: &State, preferred: &mut Vec<u32>) -> Option<u32>;
    /// Whether it never overestimates (A* with it returns optimal plans).
    fn admissible(&self) -> bool;
}

/// The heuristic a search uses, by name (the CLI's `--heuristic`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeuristicKind {
    Blind,
    Hmax,
    Ff,
    LmCut,
}

impl std::str::FromStr for HeuristicKind {
    type Err = super::PlannerError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(match s {
            "blind" => HeuristicKind::Blind,
            "hmax" => HeuristicKind::Hmax,
            "ff" => HeuristicKind::Ff,
            "lmcut" => HeuristicKind::LmCut,
            _ => {
                return Err(super::PlannerError::UnknownName {
                    what: "heuristic",
                    name: s.into(),
                    known: "blind, hmax, ff, lmcut",
                });
            }
        })
    }
}

impl HeuristicKind {
    /// A fresh evaluator for `task` restricted to the operators `rel` keeps (compiles its
    /// relaxation once).
    pub fn build(self, task: &GroundTask, rel: &Relevance) -> Box<dyn Heuristic> {
        let relaxed = || RelaxedTask::new(task, rel.mask());
        match self {
            HeuristicKind::Blind => Box::new(Blind {
                min_cost: task.operators.iter().map(|o| o.cost).min().unwrap_or(0),
            }),
            HeuristicKind::Hmax => Box::new(Hmax(Exploration::new(relaxed()))),
            HeuristicKind::Ff => Box::new(Ff::new(relaxed())),
            HeuristicKind::LmCut => Box::new(LmCut::new(relaxed())),
        }
    }
}

/// No guidance: the baseline that checks the others in tests.
pub struct Blind {
    min_cost: u32,
}

impl Heuristic for Blind {
    fn evaluate(&mut self, task: &GroundTask, s: &State, preferred: &mut Vec<u32>) -> Option<u32> {
        preferred.clear();
        Some(if task.is_goal(s) { 0 } else { self.min_cost })
    }
    fn admissible(&self) -> bool {
        true
    }
}

/// Relaxed cost propagation (generalized Dijkstra) with best supporters, shared by h_max,
/// h_add and LM-cut. Buffers are sized once per task.
struct Exploration {
    rt: RelaxedTask,
    cost: Vec<u32>,
    /// The piece that reached each fact cheapest.
    supporter: Vec<u32>,
    /// Unmet preconditions per piece; 0 means the piece is reached.
    unmet: Vec<u32>,
    /// h_max: the costliest precondition's cost; h_add: their sum.
    value: Vec<u32>,
    /// h_max: the precondition that set `value` (the piece's supporter in LM-cut).
    last_pre: Vec<u32>,
    /// (cost << 32 | fact), smallest first: one integer compare per heap step.
    heap: BinaryHeap<Reverse<u64>>,
    /// The facts that hold in the evaluated state (task facts, negated facts, `TRUE`).
    seeds: Vec<u32>,
    /// `seed_mark[f] == epoch` iff `f` is in `seeds`.
    seed_mark: Vec<u32>,
    epoch: u32,
}

impl Exploration {
    fn new(rt: RelaxedTask) -> Self {
        let (nf, np) = (rt.num_facts, rt.pieces.len());
        Exploration {
            cost: vec![INF; nf],
            supporter: vec![u32::MAX; nf],
            unmet: vec![0; np],
            value: vec![0; np],
            last_pre: vec![u32::MAX; np],
            heap: BinaryHeap::new(),
            seeds: vec![],
            seed_mark: vec![0; nf],
            epoch: 0,
            rt,
        }
    }

    /// Whether `f` holds in the state of the last `run`.
    #[inline]
    fn holds(&self, f: u32) -> bool {
        self.seed_mark[f as usize] == self.epoch
    }

    /// Propagates from the facts of `s` with per-operator `costs` (the task's own when
    /// `None`). `additive` picks h_add over h_max; `stop_at_goal` ends as soon as the
    /// goal's cost is final.
    fn run(&mut self, s: &State, costs: Option<&[u32]>, additive: bool, stop_at_goal: bool) {
        let costs = costs.unwrap_or(&self.rt.op_cost);
        self.cost.fill(INF);
        for (p, u) in self.unmet.iter_mut().enumerate() {
            let (a, b) = self.rt.pieces[p].pre;
            *u = b - a;
        }
        self.value.fill(0);
        self.heap.clear();
        self.epoch += 1;
        self.seeds.clear();
        self.seeds.extend(s.facts());
        let negs = self.rt.negated.iter().filter(|&&(f, _)| !s.get(f));
        self.seeds.extend(negs.map(|&(_, nf)| nf));
        self.seeds.push(self.rt.true_fact);
        for &f in &self.seeds {
            self.cost[f as usize] = 0;
            self.seed_mark[f as usize] = self.epoch;
            self.heap.push(key(0, f));
        }
        while let Some(Reverse(k)) = self.heap.pop() {
            let (c, f) = ((k >> 32) as u32, k as u32);
            if c > self.cost[f as usize] {
                continue;
            }
            if stop_at_goal && f == self.rt.goal {
                break;
            }
            for &p in self.rt.pre_of(f) {
                let p = p as usize;
                let v = &mut self.value[p];
                *v = if additive {
                    v.saturating_add(c)
                } else {
                    (*v).max(c)
                };
                self.unmet[p] -= 1;
                if self.unmet[p] > 0 {
                    continue;
                }
                self.last_pre[p] = f;
                let nc = self.value[p].saturating_add(self.rt.piece_cost(p, costs));
                for &a in self.rt.add(p) {
                    if nc < self.cost[a as usize] {
                        self.cost[a as usize] = nc;
                        self.supporter[a as usize] = p as u32;
                        self.heap.push(key(nc, a));
                    }
                }
            }
        }
    }

    /// After an h_max `run` (not additive, not stopped at the goal), brings the costs and
    /// the supporters up to date once the operators `ops` got cheaper under `costs`,
    /// touching only what their pieces reach (Fast Downward's incremental LM-cut
    /// exploration): costs only fall, so every reached piece stays reached. `supporter`
    /// is not kept up to date (LM-cut does not read it).
    fn lower(&mut self, ops: &[u32], costs: &[u32]) {
        self.heap.clear();
        for &op in ops {
            for p in self.rt.pieces_of(op) {
                if self.unmet[p] != 0 {
                    continue;
                }
                let nc = self.value[p].saturating_add(costs[op as usize]);
                for &a in self.rt.add(p) {
                    if nc < self.cost[a as usize] {
                        self.cost[a as usize] = nc;
                        self.heap.push(key(nc, a));
                    }
                }
            }
        }
        while let Some(Reverse(k)) = self.heap.pop() {
            let (c, f) = ((k >> 32) as u32, k as u32);
            if c > self.cost[f as usize] {
                continue;
            }
            for &p in self.rt.pre_of(f) {
                let p = p as usize;
                if self.unmet[p] != 0 || self.last_pre[p] != f || self.value[p] <= c {
                    continue;
                }
                // The costliest precondition got cheaper: the new costliest one supports p.
                let (mut v, mut arg) = (0, f);
                for &q in self.rt.pre(p) {
                    if self.cost[q as usize] > v {
                        (v, arg) = (self.cost[q as usize], q);
                    }
                }
                self.last_pre[p] = arg;
                if v == self.value[p] {
                    continue;
                }
                self.value[p] = v;
                let nc = v.saturating_add(self.rt.piece_cost(p, costs));
                for &a in self.rt.add(p) {
                    if nc < self.cost[a as usize] {
                        self.cost[a as usize] = nc;
                        self.heap.push(key(nc, a));
                    }
                }
            }
        }
    }

    fn goal_cost(&self) -> Option<u32> {
        Some(self.cost[self.rt.goal as usize]).filter(|&c| c != INF)
    }
}

/// h_max.
pub struct Hmax(Exploration);

impl Heuristic for Hmax {
    fn evaluate(&mut self, _: &GroundTask, s: &State, preferred: &mut Vec<u32>) -> Option<u32> {
        preferred.clear();
        self.0.run(s, None, false, true);
        self.0.goal_cost()
    }
    fn admissible(&self) -> bool {
        true
    }
}

/// h_FF on h_add supporters, with preferred operators.
pub struct Ff {
    ex: Exploration,
    /// Epoch marks: facts and operators already in the relaxed plan.
    fact_mark: Vec<u32>,
    op_mark: Vec<u32>,
    epoch: u32,
    stack: Vec<u32>,
}

impl Ff {
    fn new(rt: RelaxedTask) -> Self {
        Ff {
            fact_mark: vec![0; rt.num_facts],
            op_mark: vec![0; rt.op_cost.len()],
            epoch: 0,
            stack: vec![],
            ex: Exploration::new(rt),
        }
    }
}

impl Heuristic for Ff {
    fn evaluate(&mut self, task: &GroundTask, s: &State, preferred: &mut Vec<u32>) -> Option<u32> {
        preferred.clear();
        self.ex.run(s, None, true, true);
        let rt = &self.ex.rt;
        let result = self.ex.goal_cost().map(|_| {
            self.epoch += 1;
            let e = self.epoch;
            let mut h = 0u32;
            self.stack.clear();
            self.stack.push(rt.goal);
            self.fact_mark[rt.goal as usize] = e;
            while let Some(f) = self.stack.pop() {
                if self.ex.holds(f) {
                    continue;
                }
                let p = self.ex.supporter[f as usize] as usize;
                let op = rt.pieces[p].op;
                if op != NO_OP && self.op_mark[op as usize] != e {
                    self.op_mark[op as usize] = e;
                    h = h.saturating_add(rt.op_cost[op as usize]);
                    if task.operators[op as usize].applicable(s) {
                        preferred.push(op);
                    }
                }
                for &q in rt.pre(p) {
                    if self.fact_mark[q as usize] != e {
                        self.fact_mark[q as usize] = e;
                        self.stack.push(q);
                    }
                }
            }
            h
        });
        preferred.sort_unstable();
        result
    }
    fn admissible(&self) -> bool {
        false
    }
}

/// LM-cut (Helmert & Domshlak 2009), with costs shared by all pieces of an operator.
pub struct LmCut {
    ex: Exploration,
    remaining: Vec<u32>,
    zone: Vec<u32>,
    reached: Vec<u32>,
    in_cut: Vec<u32>,
    op_mark: Vec<u32>,
    epoch: u32,
    stack: Vec<u32>,
    cut: Vec<u32>,
    /// The operators a cut made cheaper.
    lowered: Vec<u32>,
}

impl LmCut {
    fn new(rt: RelaxedTask) -> Self {
        let (nf, np, no) = (rt.num_facts, rt.pieces.len(), rt.op_cost.len());
        LmCut {
            remaining: rt.op_cost.clone(),
            zone: vec![0; nf],
            reached: vec![0; nf],
            in_cut: vec![0; np],
            op_mark: vec![0; no],
            epoch: 0,
            stack: vec![],
            cut: vec![],
            lowered: vec![],
            ex: Exploration::new(rt),
        }
    }

    /// One cut: marks the goal zone and the facts reached before it, fills `self.cut`.
    fn find_cut(&mut self) {
        self.epoch += 1;
        let e = self.epoch;
        let ex = &self.ex;
        let rt = &ex.rt;
        // Goal zone: facts from which the goal is reached over zero-cost supporter edges.
        self.stack.clear();
        self.stack.push(rt.goal);
        self.zone[rt.goal as usize] = e;
        while let Some(f) = self.stack.pop() {
            for &p in rt.achievers(f) {
                let p = p as usize;
                if ex.unmet[p] != 0 || rt.piece_cost(p, &self.remaining) != 0 {
                    continue;
                }
                let sup = ex.last_pre[p];
                if self.zone[sup as usize] != e {
                    self.zone[sup as usize] = e;
                    self.stack.push(sup);
                }
            }
        }
        // Forward from the state, not entering the zone; pieces crossing into it form the cut.
        self.cut.clear();
        self.stack.clear();
        for &f in &ex.seeds {
            self.reached[f as usize] = e;
            self.stack.push(f);
        }
        while let Some(f) = self.stack.pop() {
            for &p in rt.pre_of(f) {
                let pu = p as usize;
                if ex.unmet[pu] != 0 || ex.last_pre[pu] != f {
                    continue;
                }
                for &a in rt.add(pu) {
                    if self.zone[a as usize] == e {
                        if self.in_cut[pu] != e {
                            self.in_cut[pu] = e;
                            self.cut.push(p);
                        }
                    } else if self.reached[a as usize] != e {
                        self.reached[a as usize] = e;
                        self.stack.push(a);
                    }
                }
            }
        }
    }
}

impl LmCut {
    /// One round after an h_max exploration: a cut, its cheapest cost `m` added to the
    /// bound, `m` taken off the cost of its operators, h_max brought up to date. Returns
    /// `m` (0 only if no cut was found, which a finite goal cost rules out).
    fn round(&mut self) -> u32 {
        self.find_cut();
        let rt = &self.ex.rt;
        let costs = &self.remaining;
        let cheapest = self.cut.iter().map(|&p| rt.piece_cost(p as usize, costs));
        let m = cheapest.min().unwrap_or(0);
        if m == 0 {
            return 0;
        }
        let e = self.epoch;
        self.lowered.clear();
        for &p in &self.cut {
            let op = self.ex.rt.pieces[p as usize].op;
            if self.op_mark[op as usize] != e {
                self.op_mark[op as usize] = e;
                self.remaining[op as usize] -= m;
                self.lowered.push(op);
            }
        }
        self.ex.lower(&self.lowered, &self.remaining);
        m
    }
}

impl Heuristic for LmCut {
    fn evaluate(&mut self, _: &GroundTask, s: &State, preferred: &mut Vec<u32>) -> Option<u32> {
        preferred.clear();
        self.remaining.copy_from_slice(&self.ex.rt.op_cost);
        self.ex.run(s, Some(&self.remaining), false, false);
        self.ex.goal_cost()?;
        let mut h = 0u32;
        while self.ex.cost[self.ex.rt.goal as usize] > 0 {
            match self.round() {
                0 => break,
                m => h = h.saturating_add(m),
            }
        }
        Some(h)
    }
    fn admissible(&self) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pddl::{Domain, Problem};

    fn task(domain: &str, problem: &str) -> GroundTask {
        let d = Domain::parse(domain, "d.pddl").expect("domain parses");
        let p = Problem::parse(problem, "p.pddl", &d).expect("problem parses");
        GroundTask::new(&d, &p).expect("grounds")
    }

    /// Two balls to carry to r3 through rooms whose doors need light or a key, and a
    /// switch whose conditional effects toggle the lights: disjunctive preconditions,
    /// conditional effects, negative goals and many h_max ties.
    const ROOMS: &str = "(define (domain rooms) (:requirements :adl :typing)
       (:types room ball)
       (:predicates (at ?r - room) (in ?b - ball ?r - room) (held ?b - ball)
                    (lit ?r - room) (link ?a ?b - room) (key))
       (:action move :parameters (?a ?b - room)
         :precondition (and (at ?a) (link ?a ?b) (or (key) (lit ?b)))
         :effect (and (at ?b) (not (at ?a))))
       (:action pick :parameters (?x - ball ?r - room) :precondition (and (at ?r) (in ?x ?r))
         :effect (and (held ?x) (not (in ?x ?r))))
       (:action drop :parameters (?x - ball ?r - room) :precondition (and (at ?r) (held ?x))
         :effect (and (in ?x ?r) (not (held ?x))))
       (:action switch :parameters (?r - room) :precondition (at ?r)
         :effect (forall (?q - room) (and (when (and (link ?r ?q) (lit ?q)) (not (lit ?q)))
                                          (when (and (link ?r ?q) (not (lit ?q))) (lit ?q)))))
       (:action find_key :parameters () :precondition (and (at r2) (not (lit r1))) :effect (key)))";
    const ROOMS_PROBLEM: &str = "(define (problem p) (:domain rooms)
       (:objects r1 r2 r3 - room b1 b2 - ball)
       (:init (at r1) (in b1 r1) (in b2 r2) (lit r2)
              (link r1 r2) (link r2 r1) (link r2 r3) (link r3 r2))
       (:goal (and (in b1 r3) (in b2 r3) (not (lit r2)))))";

    /// Every state reachable from the initial one, with its optimal cost to the goal
    /// (`None`: a dead end), by breadth-first search from each (unit costs).
    fn reachable_with_costs(t: &GroundTask) -> Vec<(State, Option<u32>)> {
        let bfs = |from: &State, stop_at_goal: bool| {
            let mut seen = std::collections::HashSet::from([from.clone()]);
            let mut layer = vec![from.clone()];
            let mut depth = 0;
            while !layer.is_empty() {
                if stop_at_goal && layer.iter().any(|s| t.is_goal(s)) {
                    return (seen, Some(depth));
                }
                let mut next = vec![];
                for s in &layer {
                    for op in t.applicable(s) {
                        let c = t.operators[op].apply(s);
                        if seen.insert(c.clone()) {
                            next.push(c);
                        }
                    }
                }
                layer = next;
                depth += 1;
            }
            (seen, None)
        };
        let (all, _) = bfs(&t.init, false);
        let mut all: Vec<State> = all.into_iter().collect();
        all.sort();
        all.into_iter()
            .map(|s| {
                let d = bfs(&s, true).1;
                (s, d)
            })
            .collect()
    }

    /// After every LM-cut round the incrementally updated h_max costs equal a fresh
    /// exploration under the lowered costs, every reached piece's supporter is one of its
    /// costliest preconditions, and the final bound never exceeds the true cost.
    #[test]
    fn incremental_lmcut_matches_fresh_exploration_and_is_admissible() {
        let t = task(ROOMS, ROOMS_PROBLEM);
        let rel = Relevance::everything(&t);
        let rt = RelaxedTask::new(&t, rel.mask());
        let mut lm = LmCut::new(rt.clone());
        let mut fresh = Exploration::new(rt.clone());
        let states = reachable_with_costs(&t);
        assert!(states.len() > 30, "{} states", states.len());
        let (mut rounds, mut solvable) = (0, 0);
        for (s, hstar) in &states {
            let h = lm.evaluate(&t, s, &mut vec![]);
            assert_eq!(h.is_some(), hstar.is_some(), "dead ends agree");
            let (Some(h), Some(hstar)) = (h, *hstar) else {
                continue;
            };
            solvable += 1;
            assert!(h <= hstar, "admissible: {h} > {hstar}");
            lm.remaining.copy_from_slice(&rt.op_cost);
            lm.ex.run(s, Some(&lm.remaining), false, false);
            while lm.ex.cost[rt.goal as usize] > 0 {
                assert!(lm.round() > 0);
                rounds += 1;
                fresh.run(s, Some(&lm.remaining), false, false);
                assert_eq!(lm.ex.cost, fresh.cost);
                for p in 0..rt.pieces.len() {
                    if lm.ex.unmet[p] != 0 {
                        continue;
                    }
                    let max = rt.pre(p).iter().map(|&q| lm.ex.cost[q as usize]).max();
                    assert_eq!(Some(lm.ex.value[p]), max);
                    assert_eq!(lm.ex.cost[lm.ex.last_pre[p] as usize], lm.ex.value[p]);
                }
            }
        }
        assert!(
            solvable > 10 && rounds > 20,
            "{solvable} states, {rounds} rounds"
        );
    }

    fn h(kind: HeuristicKind, t: &GroundTask) -> Option<u32> {
        kind.build(t, &Relevance::new(t))
            .evaluate(t, &t.init, &mut vec![])
    }

    /// `b` then `a`, whose two conditional effects reach both goals: h* = 2. Splitting the
    /// effects into relaxed operators with costs of their own would let LM-cut count `a`
    /// twice (3).
    #[test]
    fn lmcut_counts_an_operator_once_across_its_conditional_effects() {
        let t = task(
            "(define (domain d) (:requirements :conditional-effects)
               (:predicates (p) (q) (g1) (g2) (u))
               (:action a :parameters () :precondition (u)
                 :effect (and (when (p) (g1)) (when (q) (g2))))
               (:action b :parameters () :precondition () :effect (u)))",
            "(define (problem p) (:domain d) (:init (p) (q)) (:goal (and (g1) (g2))))",
        );
        assert_eq!(h(HeuristicKind::LmCut, &t), Some(2));
        assert_eq!(h(HeuristicKind::Hmax, &t), Some(2));
        assert_eq!(h(HeuristicKind::Ff, &t), Some(2));
    }

    /// A chain of n moves: LM-cut and h_FF are exact, h_max too (one path).
    #[test]
    fn exact_on_a_chain_and_dead_ends_detected() {
        let dom = "(define (domain c) (:requirements :typing) (:types n)
               (:predicates (at ?x - n) (next ?x ?y - n))
               (:action mv :parameters (?x ?y - n) :precondition (and (at ?x) (next ?x ?y))
                 :effect (and (at ?y) (not (at ?x)))))";
        let t = task(
            dom,
            "(define (problem p) (:domain c) (:objects a b c d - n)
               (:init (at a) (next a b) (next b c) (next c d)) (:goal (at d)))",
        );
        for k in [HeuristicKind::LmCut, HeuristicKind::Hmax, HeuristicKind::Ff] {
            assert_eq!(h(k, &t), Some(3), "{k:?}");
        }
        assert_eq!(h(HeuristicKind::Blind, &t), Some(1));
        let dead = task(
            dom,
            "(define (problem p) (:domain c) (:objects a b c d - n)
               (:init (at b) (next a b) (next c d)) (:goal (at d)))",
        );
        for k in [HeuristicKind::LmCut, HeuristicKind::Hmax, HeuristicKind::Ff] {
            assert_eq!(h(k, &dead), None, "{k:?}");
        }
    }

    /// Two independent goals, each two steps away: h_max sees only one path (2), LM-cut
    /// and h_FF add them up (4); the first step of each is preferred.
    #[test]
    fn lmcut_dominates_hmax_and_ff_prefers_applicable_plan_steps() {
        let t = task(
            "(define (domain g) (:predicates (a1) (a2) (b1) (b2) (z))
               (:action x1 :parameters () :precondition () :effect (a1))
               (:action x2 :parameters () :precondition (a1) :effect (a2))
               (:action y1 :parameters () :precondition () :effect (b1))
               (:action y2 :parameters () :precondition (b1) :effect (b2))
               (:action w :parameters () :precondition (z) :effect (a2)))",
            "(define (problem p) (:domain g) (:init) (:goal (and (a2) (b2))))",
        );
        assert_eq!(h(HeuristicKind::Hmax, &t), Some(2));
        assert_eq!(h(HeuristicKind::LmCut, &t), Some(4));
        let mut ff = HeuristicKind::Ff.build(&t, &Relevance::new(&t));
        let mut pref = vec![];
        assert_eq!(ff.evaluate(&t, &t.init, &mut pref), Some(4));
        let names: Vec<String> = pref.iter().map(|&o| t.operator_name(o as usize)).collect();
        assert_eq!(names, ["(x1)", "(y1)"]);
    }
}
