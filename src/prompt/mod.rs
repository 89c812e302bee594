//! Task → prompt text, and the compact plan syntax. A prompt is two parts: the domain
//! knowledge (identical for every task of a domain, so its keys and values are computed
//! once and shared) and the task (objects, observation, goal), followed by the plan marker
//! (the assistant turn's opening). PDDLGym's action literals (`:init` atoms whose
//! predicate is an action's name) are planning bookkeeping, not observations: they are
//! left out of the observation and of the preconditions shown.
//!
//! The compact plan syntax is one action per line, `name arg arg ...`, which
//! [`crate::pddl::parse_plan`] reads.

use std::collections::HashMap;
use std::fmt::Write as _;

use crate::pddl::ast::{Formula, Typed};
use crate::pddl::{Domain, GroundTask, Problem};

/// Version of the prompt and plan format; a bundle records the one it was trained with.
pub const FORMAT_VERSION: u32 = 2;

/// The plan ends with this (the chat turn's end), which generation stops on.
pub const END: &str = "<|im_end|>";

/// The domain knowledge part: the chat turn's opening, the types and every action with
/// its parameters, precondition and effect (action literals removed).
pub fn domain_part(d: &Domain) -> String {
    let literal = action_names(d);
    let mut s = format!("<|im_start|>user\nDomain {}.\nActions:\n", d.name);
    for a in &d.actions {
        let _ = write!(s, "{}", a.name);
        params(&mut s, &a.params);
        let pre = strip(&a.precondition, &literal);
        let _ = writeln!(s, "\n  pre: {pre}\n  eff: {}", a.effect);
    }
    s.push_str("Write the plan, one action per line: name and arguments.\n");
    s
}

fn params(s: &mut String, ps: &[Typed]) {
    for p in ps {
        let _ = write!(s, " ?{} - {}", p.name, p.ty);
    }
}

fn action_names(d: &Domain) -> Vec<&str> {
    d.actions.iter().map(|a| a.name.as_str()).collect()
}

/// `f` without atoms whose predicate is an action name.
fn strip(f: &Formula, literal: &[&str]) -> Formula {
    match f {
        Formula::And(v) => Formula::And(
            v.iter()
                .filter(
                    |x| !matches!(x, Formula::Atom(a) if literal.contains(&a.predicate.as_str())),
                )
                .map(|x| strip(x, literal))
                .collect(),
        ),
        other => other.clone(),
    }
}

/// How a task is shown: object renaming and fact order, for data augmentation.
#[derive(Debug, Clone, Default)]
pub struct View {
    /// Object name → shown name (a bijection); absent names are shown as they are.
    pub rename: HashMap<String, String>,
    /// The order of the shown `:init` facts (indices into the kept facts); empty: as
    /// written.
    pub order: Vec<usize>,
}

impl View {
    fn name<'a>(&'a self, n: &'a str) -> &'a str {
        self.rename.get(n).map_or(n, String::as_str)
    }

    /// `text` with every object name renamed (names are whole words between spaces and
    /// parentheses).
    pub fn apply(&self, text: &str) -> String {
        if self.rename.is_empty() {
            return text.to_string();
        }
        let mut out = String::with_capacity(text.len());
        let mut word = String::new();
        for c in text.chars() {
            if c.is_whitespace() || c == '(' || c == ')' {
                out.push_str(self.name(&word));
                word.clear();
                out.push(c);
            } else {
                word.push(c);
            }
        }
        out.push_str(self.name(&word));
        out
    }
}

/// The observation facts of `p`: its `:init` without action literals.
pub fn observation<'a>(d: &Domain, p: &'a Problem) -> Vec<&'a crate::pddl::ast::Fact> {
    let literal = action_names(d);
    p.init
        .iter()
        .filter(|f| !literal.contains(&f.predicate.as_str()))
        .collect()
}

/// The task part: objects by type, the observation, the goal, then the plan marker (the
/// assistant turn's opening, whose last token is the first to read memory).
///
/// Facts and goal atoms are written one a line as `predicate arg ...`, the plan's own
/// syntax, so that an action's arguments are copied from lines of the same shape. Facts
/// are grouped by predicate in the domain's declaration order (within a group in the
/// view's order): the fact a step needs, such as the agent's location, always sits at
/// the same place in the prompt.
pub fn task_part(d: &Domain, p: &Problem, view: &View) -> String {
    let mut s = String::from("Objects:");
    let mut types: Vec<String> = Vec::new();
    for o in &p.objects {
        let t = o.ty.to_string();
        if !types.contains(&t) {
            types.push(t);
        }
    }
    for t in &types {
        for o in p.objects.iter().filter(|o| o.ty.to_string() == *t) {
            let _ = write!(s, " {}", view.name(&o.name));
        }
        let _ = write!(s, " - {t};");
    }
    s.push_str("\nState:\n");
    let facts = observation(d, p);
    let mut order: Vec<usize> = if view.order.len() == facts.len() {
        view.order.clone()
    } else {
        (0..facts.len()).collect()
    };
    let rank = |pred: &str| d.predicates.iter().position(|x| x.name == pred);
    // Stable: within a predicate the view's order stays.
    order.sort_by_key(|&i| rank(&facts[i].predicate));
    for i in order {
        let f = facts[i];
        line(
            &mut s,
            view,
            &f.predicate,
            f.args.iter().map(String::as_str),
        );
    }
    s.push_str("Goal:\n");
    let conjuncts = match &p.goal {
        Formula::And(v) => v.as_slice(),
        g => std::slice::from_ref(g),
    };
    for g in conjuncts {
        match g {
            Formula::Atom(a) => line(&mut s, view, &a.predicate, a.args.iter().map(term)),
            Formula::Not(x) if matches!(**x, Formula::Atom(_)) => {
                let Formula::Atom(a) = &**x else { continue };
                s.push_str("not ");
                line(&mut s, view, &a.predicate, a.args.iter().map(term));
            }
            other => {
                let _ = writeln!(s, "{}", view.apply(&other.to_string()));
            }
        }
    }
    let _ = write!(s, "{END}\n<|im_start|>assistant\n");
    s
}

fn term(t: &crate::pddl::ast::Term) -> &str {
    match t {
        crate::pddl::ast::Term::Var(v) | crate::pddl::ast::Term::Const(v) => v,
    }
}

/// `predicate arg ...` and a newline, arguments shown through `view`.
fn line<'a>(s: &mut String, view: &View, predicate: &str, args: impl Iterator<Item = &'a str>) {
    s.push_str(predicate);
    for a in args {
        s.push(' ');
        s.push_str(view.name(a));
    }
    s.push('\n');
}

/// The compact plan text of operators `ops` of `task`, shown through `view`, ending with
/// [`END`].
pub fn plan_part(task: &GroundTask, ops: &[usize], view: &View) -> String {
    let mut s = String::new();
    for &op in ops {
        let o = &task.operators[op];
        s.push_str(&task.schemas[o.schema as usize].name);
        for &a in o.args.iter() {
            s.push(' ');
            s.push_str(view.name(&task.objects[a as usize]));
        }
        s.push('\n');
    }
    s.push_str(END);
    s
}

/// A random view of `p`: objects permuted within each declared type, facts shuffled.
pub fn random_view(d: &Domain, p: &Problem, rng: &mut crate::memory::weights::Rng) -> View {
    let mut rename = HashMap::new();
    let mut by_type: HashMap<String, Vec<&str>> = HashMap::new();
    for o in &p.objects {
        by_type.entry(o.ty.to_string()).or_default().push(&o.name);
    }
    let mut types: Vec<_> = by_type.into_iter().collect();
    types.sort();
    for (_, names) in types {
        let mut shown: Vec<&str> = names.clone();
        shuffle(&mut shown, rng);
        for (a, b) in names.iter().zip(shown) {
            rename.insert(a.to_string(), b.to_string());
        }
    }
    let mut order: Vec<usize> = (0..observation(d, p).len()).collect();
    shuffle(&mut order, rng);
    View { rename, order }
}

fn shuffle<T>(v: &mut [T], rng: &mut crate::memory::weights::Rng) {
    for i in (1..v.len()).rev() {
        v.swap(i, rng.below(i + 1));
    }
}

/// The shown name → object name map that undoes `view`'s renaming (to read a generated
/// plan back in the problem's names).
pub fn inverse(view: &View) -> View {
    View {
        rename: view
            .rename
            .iter()
            .map(|(a, b)| (b.clone(), a.clone()))
            .collect(),
        order: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::memory::weights::Rng;

    const DOMAIN: &str = "(define (domain d) (:requirements :strips :typing) (:types t)
      (:predicates (at ?x - t) (go ?x - t))
      (:action go :parameters (?x - t ?y - t)
        :precondition (and (go ?x) (at ?y)) :effect (and (at ?x) (not (at ?y)))))";
    const PROBLEM: &str = "(define (problem p) (:domain d) (:objects a b c - t)
      (:init (at a) (go a) (go b) (go c)) (:goal (and (at c))))";

    fn parsed() -> (Domain, Problem) {
        let d = Domain::parse(DOMAIN, "d.pddl").unwrap();
        let p = Problem::parse(PROBLEM, "p.pddl", &d).unwrap();
        (d, p)
    }

    #[test]
    fn action_literals_are_left_out() {
        let (d, p) = parsed();
        let k = domain_part(&d);
        assert!(k.contains("pre: (and (at ?y))"), "{k}");
        let t = task_part(&d, &p, &View::default());
        assert!(t.contains("State:\nat a\nGoal:\nat c\n"), "{t}");
        assert!(t.ends_with("<|im_start|>assistant\n"));
    }

    #[test]
    fn facts_are_grouped_by_predicate_in_domain_order() {
        let d = Domain::parse(
            "(define (domain d) (:predicates (p ?x) (q ?x)) (:action a :parameters (?x)
              :precondition (p ?x) :effect (q ?x)))",
            "d",
        )
        .unwrap();
        let p = Problem::parse(
            "(define (problem p) (:domain d) (:objects a b c)
              (:init (q a) (p b) (q c)) (:goal (and (q b) (not (p c)))))",
            "p",
            &d,
        )
        .unwrap();
        let t = task_part(&d, &p, &View::default());
        assert!(
            t.contains("State:\np b\nq a\nq c\nGoal:\nq b\nnot p c\n"),
            "{t}"
        );
    }

    #[test]
    fn a_view_renames_prompt_and_plan_alike() {
        let (d, p) = parsed();
        let task = GroundTask::new(&d, &p).unwrap();
        let op = task.operator(0, &[2, 0]).unwrap();
        let mut rng = Rng::new(5);
        let v = random_view(&d, &p, &mut rng);
        let plan = plan_part(&task, &[op], &v);
        let shown = |n: &str| v.rename[n].clone();
        assert_eq!(plan, format!("go {} {}\n{END}", shown("c"), shown("a")));
        let t = task_part(&d, &p, &v);
        assert!(t.contains(&format!("Goal:\nat {}\n", shown("c"))), "{t}");
        // The inverse view reads the plan back in the problem's names.
        assert_eq!(inverse(&v).apply(&plan), format!("go c a\n{END}"));
    }
}
