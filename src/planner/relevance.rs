//! Backward relevance: the operators that can matter for reaching the goal, found once
//! before a search, so that the search never generates the others and forgets the facts
//! nothing relevant reads (states that differ only there are one state).
//!
//! A fact is needed *true* (a positive literal of the goal or of a relevant operator's
//! precondition), needed *false* (a negative one) or needed *exactly* (in an effect
//! condition of a relevant operator: its value decides which effects fire, deletes
//! included). An operator is relevant if it adds a fact needed true or exactly, or
//! deletes one needed false or exactly; the fixpoint starts from the goal.
//!
//! Why it keeps every optimal plan: take any plan and drop its irrelevant operators. They
//! only add facts needed at most false and delete facts needed at most true, so in the
//! shortened run every fact needed true is true wherever it was, every fact needed false
//! is false wherever it was, and every fact needed exactly has the same value. Relevant
//! operators read only such facts (conditions are in negation normal form), so they stay
//! applicable with the same effects, and the goal still holds at the end: a plan that
//! costs no more. In VirtualHome this removes `find`, `look_at`, `turn_to`, `wipe`,
//! `wash`... (71 of the 159 operators of Wash_dishes_with_dishwasher/650_2).

use super::relaxed::csr;
use crate::pddl::{Cond, Condition, GroundTask, State};

/// A fact's needs, as bits.
const TRUE: u8 = 1;
const FALSE: u8 = 2;
const EXACT: u8 = 4;

/// The result of the analysis for one task.
pub struct Relevance {
    relevant: Vec<bool>,
    /// Facts no goal and no relevant operator reads.
    unread: Vec<u32>,
}

/// `of[start[f]..start[f + 1]]`: the operators filed under fact `f` (a CSR index).
fn filed((start, of): &(Vec<u32>, Vec<u32>), f: u32) -> &[u32] {
    &of[start[f as usize] as usize..start[f as usize + 1] as usize]
}

/// The fixpoint's state: what each fact is needed for, and facts whose needs grew.
struct Needs {
    need: Vec<u8>,
    queue: Vec<u32>,
}

impl Needs {
    fn add(&mut self, f: u32, bits: u8) {
        let n = &mut self.need[f as usize];
        if *n | bits != *n {
            *n |= bits;
            self.queue.push(f);
        }
    }

    /// Marks what `c` reads; `exact` for an effect condition.
    fn condition(&mut self, c: &Condition, exact: bool) {
        let (t, f) = if exact { (EXACT, EXACT) } else { (TRUE, FALSE) };
        c.pos.iter().for_each(|&x| self.add(x, t));
        c.neg.iter().for_each(|&x| self.add(x, f));
        c.complex.iter().for_each(|x| self.cond(x, t, f));
    }

    fn cond(&mut self, c: &Cond, t: u8, f: u8) {
        match c {
            Cond::Fact(x) => self.add(*x, t),
            Cond::NotFact(x) => self.add(*x, f),
            Cond::And(v) | Cond::Or(v) => v.iter().for_each(|x| self.cond(x, t, f)),
        }
    }
}

impl Relevance {
    /// Analyses `task`.
    pub fn new(task: &GroundTask) -> Relevance {
        let n = task.facts.len();
        let (mut adds, mut dels) = (vec![], vec![]);
        for (i, o) in task.operators.iter().enumerate() {
            let i = i as u32;
            let ces = o.cond_effects.iter();
            adds.extend(
                o.add
                    .iter()
                    .chain(ces.clone().flat_map(|c| &c.add))
                    .map(|&f| (f, i)),
            );
            dels.extend(
                o.del
                    .iter()
                    .chain(ces.flat_map(|c| &c.del))
                    .map(|&f| (f, i)),
            );
        }
        // Fact → the operators that can make it true, and false.
        let adders = csr(n, adds.iter().copied());
        let deleters = csr(n, dels.iter().copied());
        let mut needs = Needs {
            need: vec![0; n],
            queue: vec![],
        };
        task.goal.iter().for_each(|g| needs.condition(g, false));
        let mut relevant = vec![false; task.operators.len()];
        while let Some(f) = needs.queue.pop() {
            let need = needs.need[f as usize];
            let mut ops: &[u32] = &[];
            let mut more: &[u32] = &[];
            if need & (TRUE | EXACT) != 0 {
                ops = filed(&adders, f);
            }
            if need & (FALSE | EXACT) != 0 {
                more = filed(&deleters, f);
            }
            for &op in ops.iter().chain(more) {
                if std::mem::replace(&mut relevant[op as usize], true) {
                    continue;
                }
                let o = &task.operators[op as usize];
                needs.condition(&o.pre, false);
                o.cond_effects
                    .iter()
                    .for_each(|ce| needs.condition(&ce.cond, true));
            }
        }
        let unread = (0..n as u32)
            .filter(|&f| needs.need[f as usize] == 0)
            .collect();
        Relevance { relevant, unread }
    }

    /// Keeps every operator and fact: the search on the whole task.
    pub fn everything(task: &GroundTask) -> Relevance {
        Relevance {
            relevant: vec![true; task.operators.len()],
            unread: vec![],
        }
    }

    /// Whether operator `op` is relevant (can be part of a plan the search needs).
    #[inline]
    pub fn relevant(&self, op: u32) -> bool {
        self.relevant[op as usize]
    }

    /// Per operator, whether it is relevant.
    pub fn mask(&self) -> &[bool] {
        &self.relevant
    }

    /// How many operators are relevant.
    pub fn count(&self) -> usize {
        self.relevant.iter().filter(|&&r| r).count()
    }

    /// Clears the facts nothing relevant reads, so that states equal on the rest are one.
    #[inline]
    pub fn forget(&self, s: &mut State) {
        for &f in &self.unread {
            s.clear(f);
        }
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

    fn relevant(t: &GroundTask) -> Vec<String> {
        let r = Relevance::new(t);
        (0..t.operators.len() as u32)
            .filter(|&o| r.relevant(o))
            .map(|o| t.operator_name(o as usize))
            .collect()
    }

    /// `look` changes nothing anyone reads and `paint` only a fact no one reads; `lock`
    /// deletes `open`, which `go` needs true, and `spill` adds `wet`, which `go` needs
    /// false (both only hurt); `flip` adds `light`, which an effect condition of `go` reads.
    #[test]
    fn keeps_exactly_what_can_matter() {
        let t = task(
            "(define (domain r) (:requirements :adl)
               (:predicates (open) (at) (wet) (light) (seen) (red) (key))
               (:action go :parameters () :precondition (and (open) (not (wet)))
                 :effect (and (at) (when (light) (not (open)))))
               (:action unlock :parameters () :precondition (key) :effect (open))
               (:action look :parameters () :precondition () :effect (seen))
               (:action paint :parameters () :precondition (seen) :effect (red))
               (:action lock :parameters () :precondition () :effect (not (open)))
               (:action spill :parameters () :precondition () :effect (wet))
               (:action flip :parameters () :precondition () :effect (light)))",
            "(define (problem p) (:domain r) (:init (key)) (:goal (at)))",
        );
        assert_eq!(relevant(&t), ["(go)", "(unlock)", "(flip)"]);
        let r = Relevance::new(&t);
        let mut s = State::empty(t.facts.len());
        (0..t.facts.len() as u32).for_each(|f| s.set(f));
        r.forget(&mut s);
        let mut kept: Vec<String> = s.facts().map(|f| t.fact_name(f)).collect();
        kept.sort();
        assert_eq!(
            kept,
            ["(at)", "(light)", "(open)", "(wet)"],
            "(key) is static"
        );
        assert_eq!(r.count(), 3);
        assert_eq!(Relevance::everything(&t).count(), t.operators.len());
    }

    /// Deleting a fact some relevant operator needs false, or one an effect condition
    /// reads, is relevant.
    #[test]
    fn deletes_of_facts_needed_false_or_exactly_are_relevant() {
        let t = task(
            "(define (domain r) (:requirements :adl)
               (:predicates (wet) (at) (light) (done) (x) (y))
               (:action dry :parameters () :precondition (x) :effect (not (wet)))
               (:action go :parameters () :precondition (not (wet))
                 :effect (and (at) (when (light) (done))))
               (:action dark :parameters () :precondition (y) :effect (not (light)))
               (:action mkx :parameters () :precondition () :effect (x))
               (:action mky :parameters () :precondition () :effect (y)))",
            "(define (problem p) (:domain r) (:init (wet) (light)) (:goal (at)))",
        );
        assert_eq!(relevant(&t), ["(dry)", "(go)", "(dark)", "(mkx)", "(mky)"]);
    }
}
