//! The parsed form of PDDL domains and problems, names lowercased, checked against their
//! declarations (see `parse`). `Display` prints them back as PDDL that parses to the same
//! value, which is how the prompt module and the round-trip test see them.

use std::fmt::{self, Display, Formatter, Write as _};

use super::error::Pos;

/// The root of every type hierarchy, implicit in every domain.
pub const OBJECT: &str = "object";

/// A type as written after `-`: a name or `(either a b ...)`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TypeRef {
    Name(String),
    Either(Vec<String>),
}

impl TypeRef {
    /// The names this type stands for (one, or the alternatives of `either`).
    pub fn names(&self) -> &[String] {
        match self {
            TypeRef::Name(n) => std::slice::from_ref(n),
            TypeRef::Either(v) => v,
        }
    }
}

/// A name with its type: a parameter or quantified variable (name without `?`), a
/// constant or an object.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Typed {
    pub name: String,
    pub ty: TypeRef,
}

/// A declared type and its parent (`object` when none was written).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TypeDecl {
    pub name: String,
    pub parent: TypeRef,
}

/// A predicate or function with its typed parameters.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Signature {
    pub name: String,
    pub params: Vec<Typed>,
}

/// An argument of an atom: a variable (name without `?`) or a constant/object.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Term {
    Var(String),
    Const(String),
}

/// `(predicate term ...)`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Atom {
    pub predicate: String,
    pub args: Vec<Term>,
}

/// A goal description: a precondition, an effect condition or a goal.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Formula {
    Atom(Atom),
    Eq(Term, Term),
    Not(Box<Formula>),
    /// `(and)` and the empty formula `()` are both `And(vec![])`: true.
    And(Vec<Formula>),
    Or(Vec<Formula>),
    Imply(Box<Formula>, Box<Formula>),
    Exists(Vec<Typed>, Box<Formula>),
    Forall(Vec<Typed>, Box<Formula>),
}

/// An action's effect.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Effect {
    /// `(and)` and the empty effect `()` are both `And(vec![])`.
    And(Vec<Effect>),
    Add(Atom),
    Del(Atom),
    Forall(Vec<Typed>, Box<Effect>),
    When(Formula, Box<Effect>),
    /// `(increase (total-cost) N)` of `:action-costs`.
    IncreaseCost(u32),
}

/// An action schema.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Action {
    pub name: String,
    pub params: Vec<Typed>,
    pub precondition: Formula,
    pub effect: Effect,
}

/// A parsed domain.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Domain {
    pub name: String,
    /// As written, with the colon (`:strips`).
    pub requirements: Vec<String>,
    pub types: Vec<TypeDecl>,
    pub constants: Vec<Typed>,
    pub predicates: Vec<Signature>,
    pub functions: Vec<Signature>,
    pub actions: Vec<Action>,
    /// Names used in action bodies that are not constants of the domain, with where they
    /// first appear. Domains written for Fast Downward (ALFWorld's) rely on the problem to
    /// declare them; the problem parser checks each one and reports it here if it does not.
    pub free_names: Vec<(String, Pos)>,
}

/// A ground atom of the initial state: `(predicate object ...)`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Fact {
    pub predicate: String,
    pub args: Vec<String>,
}

/// A parsed problem, checked against its domain.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    pub name: String,
    pub domain: String,
    pub objects: Vec<Typed>,
    pub init: Vec<Fact>,
    /// `(= (function object ...) value)` entries of `:init` (action costs).
    pub numeric_init: Vec<(Fact, i64)>,
    pub goal: Formula,
    /// `(:metric minimize (total-cost))` was given.
    pub minimize_cost: bool,
}

impl Domain {
    /// The predicate declaration called `name`.
    pub fn predicate(&self, name: &str) -> Option<&Signature> {
        self.predicates.iter().find(|p| p.name == name)
    }

    /// The action schema called `name`.
    pub fn action(&self, name: &str) -> Option<&Action> {
        self.actions.iter().find(|a| a.name == name)
    }

    /// Whether the domain declares `:requirement` (`:adl` implies its parts).
    pub fn requires(&self, requirement: &str) -> bool {
        self.requirements.iter().any(|r| r == requirement)
    }
}

impl Formula {
    /// The top-level conjuncts: the sub-goals counted by the paper's CGC metric.
    pub fn conjuncts(&self) -> &[Formula] {
        match self {
            Formula::And(v) => v,
            f => std::slice::from_ref(f),
        }
    }
}

impl Display for TypeRef {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        match self {
            TypeRef::Name(n) => f.write_str(n),
            TypeRef::Either(v) => write!(f, "(either {})", v.join(" ")),
        }
    }
}

/// Writes `a b - t c - u` (`?a ?b - t` for variables).
fn typed_list(f: &mut Formatter<'_>, list: &[Typed], var: bool) -> fmt::Result {
    for (i, t) in list.iter().enumerate() {
        if i > 0 {
            f.write_char(' ')?;
        }
        let q = if var { "?" } else { "" };
        write!(f, "{q}{} - {}", t.name, t.ty)?;
    }
    Ok(())
}

impl Display for Term {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        match self {
            Term::Var(v) => write!(f, "?{v}"),
            Term::Const(c) => f.write_str(c),
        }
    }
}

impl Display for Atom {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        write!(f, "({}", self.predicate)?;
        for a in &self.args {
            write!(f, " {a}")?;
        }
        f.write_char(')')
    }
}

impl Display for Fact {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        write!(f, "({}", self.predicate)?;
        for a in &self.args {
            write!(f, " {a}")?;
        }
        f.write_char(')')
    }
}

struct Quantified<'a>(&'a [Typed]);

impl Display for Quantified<'_> {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        f.write_char('(')?;
        typed_list(f, self.0, true)?;
        f.write_char(')')
    }
}

fn list<T: Display>(f: &mut Formatter<'_>, head: &str, items: &[T]) -> fmt::Result {
    write!(f, "({head}")?;
    for i in items {
        write!(f, " {i}")?;
    }
    f.write_char(')')
}

impl Display for Formula {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        match self {
            Formula::Atom(a) => a.fmt(f),
            Formula::Eq(a, b) => write!(f, "(= {a} {b})"),
            Formula::Not(x) => write!(f, "(not {x})"),
            Formula::And(v) => list(f, "and", v),
            Formula::Or(v) => list(f, "or", v),
            Formula::Imply(a, b) => write!(f, "(imply {a} {b})"),
            Formula::Exists(v, x) => write!(f, "(exists {} {x})", Quantified(v)),
            Formula::Forall(v, x) => write!(f, "(forall {} {x})", Quantified(v)),
        }
    }
}

impl Display for Effect {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        match self {
            Effect::And(v) => list(f, "and", v),
            Effect::Add(a) => a.fmt(f),
            Effect::Del(a) => write!(f, "(not {a})"),
            Effect::Forall(v, x) => write!(f, "(forall {} {x})", Quantified(v)),
            Effect::When(c, x) => write!(f, "(when {c} {x})"),
            Effect::IncreaseCost(n) => write!(f, "(increase (total-cost) {n})"),
        }
    }
}

impl Display for Signature {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        write!(f, "({}", self.name)?;
        if !self.params.is_empty() {
            f.write_char(' ')?;
            typed_list(f, &self.params, true)?;
        }
        f.write_char(')')
    }
}

impl Display for Action {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        writeln!(f, "  (:action {}", self.name)?;
        writeln!(f, "    :parameters {}", Quantified(&self.params))?;
        writeln!(f, "    :precondition {}", self.precondition)?;
        writeln!(f, "    :effect {})", self.effect)
    }
}

impl Display for Domain {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        writeln!(f, "(define (domain {})", self.name)?;
        if !self.requirements.is_empty() {
            writeln!(f, "  (:requirements {})", self.requirements.join(" "))?;
        }
        if !self.types.is_empty() {
            f.write_str("  (:types")?;
            for t in &self.types {
                write!(f, " {} - {}", t.name, t.parent)?;
            }
            writeln!(f, ")")?;
        }
        if !self.constants.is_empty() {
            f.write_str("  (:constants ")?;
            typed_list(f, &self.constants, false)?;
            writeln!(f, ")")?;
        }
        f.write_str("  (:predicates")?;
        for p in &self.predicates {
            write!(f, " {p}")?;
        }
        writeln!(f, ")")?;
        if !self.functions.is_empty() {
            f.write_str("  (:functions")?;
            for p in &self.functions {
                write!(f, " {p} - number")?;
            }
            writeln!(f, ")")?;
        }
        for a in &self.actions {
            a.fmt(f)?;
        }
        writeln!(f, ")")
    }
}

impl Display for Problem {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        writeln!(f, "(define (problem {})", self.name)?;
        writeln!(f, "  (:domain {})", self.domain)?;
        f.write_str("  (:objects ")?;
        typed_list(f, &self.objects, false)?;
        writeln!(f, ")")?;
        f.write_str("  (:init")?;
        for a in &self.init {
            write!(f, "\n    {a}")?;
        }
        for (a, v) in &self.numeric_init {
            write!(f, "\n    (= {a} {v})")?;
        }
        writeln!(f, ")")?;
        writeln!(f, "  (:goal {})", self.goal)?;
        if self.minimize_cost {
            writeln!(f, "  (:metric minimize (total-cost))")?;
        }
        writeln!(f, ")")
    }
}
