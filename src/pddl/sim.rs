//! The simulator: PDDL semantics on a `GroundTask`. An operator applies when its
//! precondition holds; its conditional effects are evaluated in the state *before* the
//! action, all deletes are applied before all adds (so an atom both added and deleted
//! ends up true), and the goal's top-level conjuncts are counted for the paper's CGC.

use super::ground::{Cond, Condition, GroundTask, Operator};
use super::state::State;

impl Cond {
    /// Whether the condition tree holds in `s`.
    pub fn holds(&self, s: &State) -> bool {
        match self {
            Cond::Fact(f) => s.get(*f),
            Cond::NotFact(f) => !s.get(*f),
            Cond::And(v) => v.iter().all(|c| c.holds(s)),
            Cond::Or(v) => v.iter().any(|c| c.holds(s)),
        }
    }
}

impl Condition {
    /// Whether the conjunction holds in `s`.
    #[inline]
    pub fn holds(&self, s: &State) -> bool {
        self.pos.iter().all(|&f| s.get(f))
            && !self.neg.iter().any(|&f| s.get(f))
            && self.complex.iter().all(|c| c.holds(s))
    }
}

impl Operator {
    /// Whether the operator can be applied in `s`.
    #[inline]
    pub fn applicable(&self, s: &State) -> bool {
        self.pre.holds(s)
    }

    /// Writes the successor of `s` into `out` (same task), without allocating. Does not
    /// check applicability.
    #[inline]
    pub fn apply_into(&self, s: &State, out: &mut State) {
        out.copy_from(s);
        for &f in &self.del {
            out.clear(f);
        }
        for ce in &self.cond_effects {
            if ce.cond.holds(s) {
                for &f in &ce.del {
                    out.clear(f);
                }
            }
        }
        for &f in &self.add {
            out.set(f);
        }
        for ce in &self.cond_effects {
            if ce.cond.holds(s) {
                for &f in &ce.add {
                    out.set(f);
                }
            }
        }
    }

    /// The successor of `s` (does not check applicability).
    pub fn apply(&self, s: &State) -> State {
        let mut out = s.clone();
        self.apply_into(s, &mut out);
        out
    }
}

impl GroundTask {
    /// Whether every goal conjunct holds in `s`.
    pub fn is_goal(&self, s: &State) -> bool {
        self.goal.iter().all(|c| c.holds(s))
    }

    /// How many of the goal's top-level conjuncts hold in `s` (numerator of CGC).
    pub fn goals_met(&self, s: &State) -> usize {
        self.goal.iter().filter(|c| c.holds(s)).count()
    }

    /// The operators applicable in `s`, by index (a linear scan; a search builds its own
    /// successor generator).
    pub fn applicable<'a>(&'a self, s: &'a State) -> impl Iterator<Item = usize> + 'a {
        self.operators
            .iter()
            .enumerate()
            .filter(move |(_, o)| o.applicable(s))
            .map(|(i, _)| i)
    }
}

#[cfg(test)]
mod tests {
    use crate::pddl::{Domain, GroundTask, Problem};

    const DOMAIN: &str = "(define (domain sem)
      (:requirements :adl)
      (:predicates (a) (b) (c) (lamp ?x) (lit ?x))
      ; deletes and adds (b): the add wins
      (:action both :parameters () :precondition (a) :effect (and (not (b)) (b) (not (a))))
      ; a conditional effect reads the state before the action, not after (not (a))
      (:action cond :parameters () :precondition () :effect (and (not (a)) (when (a) (c))))
      ; toggle every lamp: each condition is evaluated before any lamp changes
      (:action toggle :parameters () :precondition ()
        :effect (forall (?x) (and (when (lit ?x) (not (lit ?x))) (when (not (lit ?x)) (lit ?x))))))";

    fn task(init: &str) -> GroundTask {
        let d = Domain::parse(DOMAIN, "sem.pddl").expect("domain parses");
        let p = Problem::parse(
            &format!("(define (problem p) (:domain sem) (:objects l1 l2) (:init {init}) (:goal (and (b) (c) (lit l1))))"),
            "p.pddl",
            &d,
        )
        .expect("problem parses");
        GroundTask::new(&d, &p).expect("grounds")
    }

    fn op(t: &GroundTask, name: &str) -> usize {
        let s = t.schema_index(name).expect("schema");
        t.operator(s, &[]).expect("operator")
    }

    fn holds(t: &GroundTask, s: &crate::pddl::State, fact: &str) -> bool {
        s.facts().any(|f| t.fact_name(f) == fact)
    }

    #[test]
    fn delete_before_add() {
        let t = task("(a) (b)");
        let o = &t.operators[op(&t, "both")];
        assert!(o.applicable(&t.init));
        let s = o.apply(&t.init);
        assert!(holds(&t, &s, "(b)") && !holds(&t, &s, "(a)"));
        assert!(!o.applicable(&s));
    }

    #[test]
    fn conditional_effects_see_the_state_before() {
        let t = task("(a) (lit l1)");
        let s = t.operators[op(&t, "cond")].apply(&t.init);
        assert!(holds(&t, &s, "(c)") && !holds(&t, &s, "(a)"));
        let s = t.operators[op(&t, "toggle")].apply(&s);
        assert!(!holds(&t, &s, "(lit l1)") && holds(&t, &s, "(lit l2)"));
        assert_eq!(
            t.goals_met(&t.init),
            1,
            "(lit l1) holds, (b) and (c) do not"
        );
        assert_eq!(t.goals_met(&s), 1, "(c) holds now, (lit l1) not");
        assert!(!t.is_goal(&s));
    }
}
