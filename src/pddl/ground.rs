//! Grounding: from a parsed domain and problem to a `GroundTask` a search can run on fast,
//! in the manner of Fast Downward's translator.
//!
//! 1. Names become ids; objects are grouped by type (with the hierarchy and `either`).
//! 2. Predicates no action changes are *static*; their atoms are looked up in `:init`
//!    and folded to true/false, and static literals of a precondition prune parameter
//!    bindings while they are enumerated.
//! 3. Formulas are put into negation normal form and grounded (`exists` → `or`,
//!    `forall` → `and` over the objects), conditional effects kept as
//!    (condition, add, delete).
//! 4. A relaxed reachability fixpoint (deletes and negative literals ignored) keeps only
//!    the operators and conditional effects that can ever fire. Atoms never reached are
//!    false, atoms of `:init` never deleted are true; both are folded away, and the
//!    remaining atoms are the task's facts, numbered densely for the bitset `State`.

use std::collections::{HashMap, HashSet};
use std::sync::Arc;

use super::ast::{self, Domain, Effect, Formula, OBJECT, Problem, Term, TypeRef};
use super::error::GroundError;
use super::state::State;

/// A fact's index in `GroundTask::facts` and bit in a `State`.
pub type FactId = u32;
/// An object's index in `GroundTask::objects` (domain constants first).
pub type ObjectId = u32;

/// A grounded atom: predicate index and object arguments.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct GroundAtom {
    pub predicate: u32,
    pub args: Box<[ObjectId]>,
}

/// A grounded condition tree, for what does not flatten into literal lists (ADL).
/// `And(vec![])` is true and `Or(vec![])` false.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Cond {
    Fact(FactId),
    NotFact(FactId),
    And(Vec<Cond>),
    Or(Vec<Cond>),
}

/// A conjunction: facts that must hold, facts that must not, and further sub-conditions
/// (disjunctions from `or`/`exists`/`imply`). A STRIPS precondition has `complex` empty.
#[derive(Debug, Clone, Default, PartialEq, Eq, Hash)]
pub struct Condition {
    pub pos: Vec<FactId>,
    pub neg: Vec<FactId>,
    pub complex: Vec<Cond>,
}

/// A conditional effect: when `cond` holds in the state *before* the action, `del` is
/// removed and `add` added (with the operator's other effects: deletes first).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CondEffect {
    pub cond: Condition,
    pub add: Vec<FactId>,
    pub del: Vec<FactId>,
}

/// A grounded action.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Operator {
    /// Index of the lifted action in `GroundTask::schemas`.
    pub schema: u32,
    pub args: Box<[ObjectId]>,
    pub pre: Condition,
    pub add: Vec<FactId>,
    pub del: Vec<FactId>,
    pub cond_effects: Vec<CondEffect>,
    /// `(increase (total-cost) N)`; without it 1, or 0 in a domain with `:action-costs`.
    pub cost: u32,
}

/// A term of a lifted formula: a variable slot of the binding or an object.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum LTerm {
    Var(u16),
    Obj(ObjectId),
}

/// Quantified variables with the objects each ranges over.
pub(crate) type QVars = Vec<(u16, Arc<[ObjectId]>)>;

/// A lifted formula in negation normal form, names resolved to ids.
#[derive(Debug, Clone)]
pub(crate) enum LF {
    Atom(bool, u32, Vec<LTerm>),
    Eq(bool, LTerm, LTerm),
    And(Vec<LF>),
    Or(Vec<LF>),
    Exists(QVars, Box<LF>),
    Forall(QVars, Box<LF>),
}

#[derive(Debug, Clone)]
pub(crate) enum LE {
    Lit(bool, u32, Vec<LTerm>),
    And(Vec<LE>),
    Forall(QVars, Box<LE>),
    When(LF, Box<LE>),
}

/// A lifted action with names resolved: what plan reading and the validator's
/// explanations work on.
#[derive(Debug, Clone)]
pub struct Schema {
    pub name: String,
    /// Parameter names (without `?`) and the objects each may take.
    pub params: Vec<(String, Arc<[ObjectId]>)>,
    /// The precondition's top-level conjuncts as written, for messages.
    pub(crate) pre_text: Vec<Formula>,
    /// The same conjuncts compiled.
    pub(crate) pre: Vec<LF>,
    pub(crate) effect: LE,
    pub(crate) vars: usize,
}

/// A grounded task: what the simulator runs and the planner searches.
#[derive(Debug, Clone)]
pub struct GroundTask {
    pub domain_name: String,
    pub problem_name: String,
    pub objects: Vec<String>,
    /// Each object's declared type, as written (for the paper's `obj:type` plan form).
    pub object_types: Vec<String>,
    pub predicates: Vec<String>,
    pub facts: Vec<GroundAtom>,
    pub operators: Vec<Operator>,
    pub schemas: Vec<Schema>,
    /// Each schema's parameter types as written (for messages).
    pub schema_param_types: Vec<Vec<String>>,
    pub init: State,
    /// The goal's top-level conjuncts (the sub-goals of CGC), each grounded; a conjunct
    /// that can never hold is `Or([])` in `complex`.
    pub goal: Vec<Condition>,
    /// The goal's top-level conjuncts as written.
    pub goal_text: Vec<Formula>,
    /// `[predicate, args...]` → fact id.
    fact_index: HashMap<Box<[u32]>, FactId>,
    /// `[schema, args...]` → operator index.
    op_index: HashMap<Box<[u32]>, usize>,
    /// `[predicate, args...]` of atoms true in every reachable state that are not facts
    /// (static atoms of `:init`, and `:init` atoms no operator deletes).
    always: HashSet<Box<[u32]>>,
}

/// A grounded formula during construction: constant or a tree.
#[derive(Debug, Clone)]
enum G {
    True,
    False,
    C(Cond),
}

fn g_and(items: impl IntoIterator<Item = G>) -> G {
    let mut v = vec![];
    for g in items {
        match g {
            G::True => {}
            G::False => return G::False,
            G::C(Cond::And(inner)) => v.extend(inner),
            G::C(c) => v.push(c),
        }
    }
    match v.len() {
        0 => G::True,
        1 => G::C(v.pop().expect("one element")),
        _ => G::C(Cond::And(v)),
    }
}

fn g_or(items: impl IntoIterator<Item = G>) -> G {
    let mut v = vec![];
    for g in items {
        match g {
            G::False => {}
            G::True => return G::True,
            G::C(Cond::Or(inner)) => v.extend(inner),
            G::C(c) => v.push(c),
        }
    }
    match v.len() {
        0 => G::False,
        1 => G::C(v.pop().expect("one element")),
        _ => G::C(Cond::Or(v)),
    }
}

/// What an atom is known to be while grounding.
enum AtomVal {
    True,
    False,
    Fact(u32),
}

/// Re-grounds `c` with each fact mapped by `f` (constants folded).
fn fold(c: &Cond, f: &impl Fn(u32) -> AtomVal) -> G {
    match c {
        Cond::Fact(a) => match f(*a) {
            AtomVal::True => G::True,
            AtomVal::False => G::False,
            AtomVal::Fact(x) => G::C(Cond::Fact(x)),
        },
        Cond::NotFact(a) => match f(*a) {
            AtomVal::True => G::False,
            AtomVal::False => G::True,
            AtomVal::Fact(x) => G::C(Cond::NotFact(x)),
        },
        Cond::And(v) => g_and(v.iter().map(|c| fold(c, f))),
        Cond::Or(v) => g_or(v.iter().map(|c| fold(c, f))),
    }
}

fn fold_g(g: &G, f: &impl Fn(u32) -> AtomVal) -> G {
    match g {
        G::C(c) => fold(c, f),
        other => other.clone(),
    }
}

/// Satisfiable under the delete relaxation: negative literals assumed true.
fn relaxed(c: &Cond, reached: &[bool]) -> bool {
    match c {
        Cond::Fact(a) => reached[*a as usize],
        Cond::NotFact(_) => true,
        Cond::And(v) => v.iter().all(|c| relaxed(c, reached)),
        Cond::Or(v) => v.iter().any(|c| relaxed(c, reached)),
    }
}

fn relaxed_g(g: &G, reached: &[bool]) -> bool {
    match g {
        G::True => true,
        G::False => false,
        G::C(c) => relaxed(c, reached),
    }
}

impl Condition {
    /// The condition that never holds.
    pub fn never() -> Self {
        Condition {
            complex: vec![Cond::Or(vec![])],
            ..Default::default()
        }
    }

    /// Whether this is a plain conjunction of literals (STRIPS with negation).
    pub fn is_literal_conjunction(&self) -> bool {
        self.complex.is_empty()
    }

    fn from_g(g: G) -> Option<Condition> {
        let mut c = Condition::default();
        let items = match g {
            G::False => return None,
            G::True => vec![],
            G::C(Cond::And(v)) => v,
            G::C(x) => vec![x],
        };
        for x in items {
            match x {
                Cond::Fact(f) => c.pos.push(f),
                Cond::NotFact(f) => c.neg.push(f),
                other => c.complex.push(other),
            }
        }
        c.pos.sort_unstable();
        c.pos.dedup();
        c.neg.sort_unstable();
        c.neg.dedup();
        if c.pos.iter().any(|f| c.neg.binary_search(f).is_ok()) {
            return None;
        }
        Some(c)
    }
}

/// An operator before reachability, over provisional atom ids.
struct Proto {
    schema: u32,
    args: Box<[u32]>,
    pre: G,
    add: Vec<u32>,
    del: Vec<u32>,
    ceffs: Vec<(G, Vec<u32>, Vec<u32>)>,
    cost: u32,
}

/// The result of the relaxed reachability fixpoint over provisional atoms.
struct Reach {
    reached: Vec<bool>,
    in_init: Vec<bool>,
    /// Operators whose precondition is relaxed-reachable.
    on: Vec<bool>,
    /// Per operator, its conditional effects whose condition is relaxed-reachable.
    fired: Vec<Vec<bool>>,
    /// Atoms some reachable operator or conditional effect deletes.
    deleted: Vec<bool>,
}

impl Reach {
    /// Iterates to the fixpoint: deletes and negative literals ignored, so every atom
    /// and operator of a reachable state is kept (an over-approximation).
    fn run(protos: &[Proto], init: &[u32], n: usize) -> Reach {
        let mut reached = vec![false; n];
        let mut in_init = vec![false; n];
        for &a in init {
            reached[a as usize] = true;
            in_init[a as usize] = true;
        }
        let mut on = vec![false; protos.len()];
        let mut fired: Vec<Vec<bool>> = protos.iter().map(|p| vec![false; p.ceffs.len()]).collect();
        let mut changed = true;
        while changed {
            changed = false;
            for (i, p) in protos.iter().enumerate() {
                if !on[i] {
                    if !relaxed_g(&p.pre, &reached) {
                        continue;
                    }
                    on[i] = true;
                    for &a in &p.add {
                        changed |= !std::mem::replace(&mut reached[a as usize], true);
                    }
                }
                for (j, (c, add, _)) in p.ceffs.iter().enumerate() {
                    if !fired[i][j] && relaxed_g(c, &reached) {
                        fired[i][j] = true;
                        for &a in add {
                            changed |= !std::mem::replace(&mut reached[a as usize], true);
                        }
                    }
                }
            }
        }
        let mut deleted = vec![false; n];
        for (i, p) in protos.iter().enumerate() {
            if !on[i] {
                continue;
            }
            for &a in &p.del {
                deleted[a as usize] = true;
            }
            for (j, (_, _, del)) in p.ceffs.iter().enumerate() {
                if fired[i][j] {
                    for &a in del {
                        deleted[a as usize] = true;
                    }
                }
            }
        }
        Reach {
            reached,
            in_init,
            on,
            fired,
            deleted,
        }
    }
}

/// Names resolved to ids, and the atom table under construction.
struct Grounder<'a> {
    objects: HashMap<&'a str, ObjectId>,
    type_objects: HashMap<&'a str, Vec<ObjectId>>,
    predicates: HashMap<&'a str, u32>,
    fluent: Vec<bool>,
    /// `[pred, args...]` of static atoms of `:init`.
    statics: HashSet<Box<[u32]>>,
    /// Provisional atoms of fluent predicates, interned.
    atoms: HashMap<Box<[u32]>, u32>,
    atom_list: Vec<Box<[u32]>>,
    key: Vec<u32>,
}

impl GroundTask {
    /// Grounds `problem` over `domain`. Meant for a problem parsed against the domain; an
    /// AST built otherwise with an undeclared name is refused with `Undeclared`.
    pub fn new(domain: &Domain, problem: &Problem) -> Result<GroundTask, GroundError> {
        let mut g = Grounder::new(domain, problem)?;
        let schemas = domain
            .actions
            .iter()
            .map(|a| g.schema(a))
            .collect::<Result<Vec<_>, _>>()?;

        let mut reached_init = vec![];
        for fact in &problem.init {
            let p = g.predicates[fact.predicate.as_str()];
            let args: Vec<u32> = fact.args.iter().map(|o| g.objects[o.as_str()]).collect();
            if g.fluent[p as usize] {
                reached_init.push(g.intern(p, &args));
            } else {
                let mut k = vec![p];
                k.extend(&args);
                g.statics.insert(k.into_boxed_slice());
            }
        }

        let goal_text: Vec<Formula> = problem.goal.conjuncts().to_vec();
        let mut goal_g = vec![];
        for f in &goal_text {
            let (lf, vars) = g.compile_closed(f);
            let mut b = vec![0; vars];
            goal_g.push(g.ground_lf(&lf, &mut b));
        }

        let cost_default = if domain.requires(":action-costs") {
            0
        } else {
            1
        };
        let mut protos = vec![];
        for (si, (s, a)) in schemas.iter().zip(&domain.actions).enumerate() {
            let cost = action_cost(&a.effect, cost_default);
            for args in g.bindings(s) {
                let mut b = vec![0; s.vars];
                b[..args.len()].copy_from_slice(&args);
                let pre = g_and(
                    s.pre
                        .iter()
                        .map(|lf| g.ground_lf(lf, &mut b))
                        .collect::<Vec<_>>(),
                );
                if matches!(pre, G::False) {
                    continue;
                }
                let mut p = Proto {
                    schema: si as u32,
                    args: args.into_boxed_slice(),
                    pre,
                    add: vec![],
                    del: vec![],
                    ceffs: vec![],
                    cost,
                };
                g.ground_effect(&s.effect, &mut b, None, &mut p);
                protos.push(p);
            }
        }

        let n = g.atom_list.len();
        let Reach {
            reached,
            in_init,
            on,
            fired,
            deleted,
        } = Reach::run(&protos, &reached_init, n);

        // Dense fact ids for the atoms that stay variable.
        let mut final_id = vec![u32::MAX; n];
        let mut facts = vec![];
        let mut fact_index = HashMap::new();
        let mut always = g.statics.clone();
        for a in 0..n {
            let key = &g.atom_list[a];
            if reached[a] && (deleted[a] || !in_init[a]) {
                final_id[a] = facts.len() as u32;
                fact_index.insert(key.clone(), facts.len() as u32);
                facts.push(GroundAtom {
                    predicate: key[0],
                    args: key[1..].into(),
                });
            } else if reached[a] {
                always.insert(key.clone());
            }
        }
        if facts.len() > u32::MAX as usize / 2 {
            return Err(GroundError::TooMany {
                what: "facts",
                count: facts.len(),
                limit: u32::MAX as usize / 2,
            });
        }
        let val = |a: u32| -> AtomVal {
            let a = a as usize;
            if !reached[a] {
                AtomVal::False
            } else if final_id[a] == u32::MAX {
                AtomVal::True
            } else {
                AtomVal::Fact(final_id[a])
            }
        };
        let map_list = |v: &[u32]| -> Vec<u32> {
            let mut out: Vec<u32> = v
                .iter()
                .filter(|&&a| final_id[a as usize] != u32::MAX)
                .map(|&a| final_id[a as usize])
                .collect();
            out.sort_unstable();
            out.dedup();
            out
        };

        let mut operators = vec![];
        let mut op_index = HashMap::new();
        for (i, p) in protos.iter().enumerate() {
            if !on[i] {
                continue;
            }
            let Some(pre) = Condition::from_g(fold_g(&p.pre, &val)) else {
                continue;
            };
            let mut add = map_list(&p.add);
            let mut del = map_list(&p.del);
            let mut cond_effects = vec![];
            for (j, (c, a, d)) in p.ceffs.iter().enumerate() {
                if !fired[i][j] {
                    continue;
                }
                let c = fold_g(c, &val);
                let (a, d) = (map_list(a), map_list(d));
                if a.is_empty() && d.is_empty() {
                    continue;
                }
                match c {
                    G::False => {}
                    G::True => {
                        add.extend(a);
                        del.extend(d);
                    }
                    c => {
                        if let Some(cond) = Condition::from_g(c) {
                            cond_effects.push(CondEffect {
                                cond,
                                add: a,
                                del: d,
                            });
                        }
                    }
                }
            }
            for v in [&mut add, &mut del] {
                v.sort_unstable();
                v.dedup();
            }
            let mut key = vec![p.schema];
            key.extend(p.args.iter());
            op_index.insert(key.into_boxed_slice(), operators.len());
            operators.push(Operator {
                schema: p.schema,
                args: p.args.clone(),
                pre,
                add,
                del,
                cond_effects,
                cost: p.cost,
            });
        }

        let mut init = State::empty(facts.len());
        for &a in &reached_init {
            if final_id[a as usize] != u32::MAX {
                init.set(final_id[a as usize]);
            }
        }
        let goal = goal_g
            .iter()
            .map(|x| Condition::from_g(fold_g(x, &val)).unwrap_or_else(Condition::never))
            .collect();

        let mut objects = vec![String::new(); g.objects.len()];
        let mut object_types = objects.clone();
        for t in domain.constants.iter().chain(&problem.objects) {
            let id = g.objects[t.name.as_str()] as usize;
            objects[id] = t.name.clone();
            object_types[id] = t.ty.to_string();
        }
        Ok(GroundTask {
            domain_name: domain.name.clone(),
            problem_name: problem.name.clone(),
            objects,
            object_types,
            predicates: domain.predicates.iter().map(|p| p.name.clone()).collect(),
            facts,
            operators,
            schemas,
            schema_param_types: domain
                .actions
                .iter()
                .map(|a| a.params.iter().map(|p| p.ty.to_string()).collect())
                .collect(),
            init,
            goal,
            goal_text,
            fact_index,
            op_index,
            always,
        })
    }

    /// The id of the fact `(predicate args...)`, if it is a fact of the task (an atom that
    /// can change). Other atoms are constant: see `atom_holds`.
    pub fn fact_id(&self, predicate: u32, args: &[ObjectId]) -> Option<FactId> {
        let mut k = Vec::with_capacity(args.len() + 1);
        k.push(predicate);
        k.extend_from_slice(args);
        self.fact_index.get(&k[..]).copied()
    }

    /// Whether the atom `[predicate, args...]` holds in `state`, whether or not it is a
    /// fact (atoms folded away by grounding are constant in every reachable state).
    pub(crate) fn atom_holds(&self, key: &[u32], state: &State) -> bool {
        match self.fact_index.get(key) {
            Some(&f) => state.get(f),
            None => self.always.contains(key),
        }
    }

    /// The operator for action `schema` with `args`, if grounding kept it (it did not if
    /// it can never be applicable).
    pub fn operator(&self, schema: u32, args: &[ObjectId]) -> Option<usize> {
        let mut k = Vec::with_capacity(args.len() + 1);
        k.push(schema);
        k.extend_from_slice(args);
        self.op_index.get(&k[..]).copied()
    }

    /// `(name arg ...)`: the FD/VAL form of operator `op`.
    pub fn operator_name(&self, op: usize) -> String {
        let o = &self.operators[op];
        let mut s = format!("({}", self.schemas[o.schema as usize].name);
        for &a in o.args.iter() {
            s.push(' ');
            s.push_str(&self.objects[a as usize]);
        }
        s.push(')');
        s
    }

    /// `(pred arg ...)` of fact `f`.
    pub fn fact_name(&self, f: FactId) -> String {
        let a = &self.facts[f as usize];
        let mut s = format!("({}", self.predicates[a.predicate as usize]);
        for &o in a.args.iter() {
            s.push(' ');
            s.push_str(&self.objects[o as usize]);
        }
        s.push(')');
        s
    }

    /// The index of the schema called `name`.
    pub fn schema_index(&self, name: &str) -> Option<u32> {
        self.schemas
            .iter()
            .position(|s| s.name == name)
            .map(|i| i as u32)
    }

    /// The id of the object called `name`.
    pub fn object_id(&self, name: &str) -> Option<ObjectId> {
        self.objects
            .iter()
            .position(|o| o == name)
            .map(|i| i as u32)
    }
}

/// The total cost increase at the top level of an effect (`default` when there is none).
fn action_cost(e: &Effect, default: u32) -> u32 {
    fn sum(e: &Effect) -> Option<u32> {
        match e {
            Effect::IncreaseCost(n) => Some(*n),
            Effect::And(v) => v.iter().filter_map(sum).reduce(|a, b| a.saturating_add(b)),
            _ => None,
        }
    }
    sum(e).unwrap_or(default)
}

impl<'a> Grounder<'a> {
    fn new(domain: &'a Domain, problem: &'a Problem) -> Result<Self, GroundError> {
        let all: Vec<&ast::Typed> = domain.constants.iter().chain(&problem.objects).collect();
        if all.len() >= u32::MAX as usize {
            return Err(GroundError::TooMany {
                what: "objects",
                count: all.len(),
                limit: u32::MAX as usize - 1,
            });
        }
        let objects: HashMap<&str, ObjectId> = all
            .iter()
            .enumerate()
            .map(|(i, t)| (t.name.as_str(), i as u32))
            .collect();
        // Ancestors of each type (itself included), through `either` parents too.
        let parents: HashMap<&str, &TypeRef> = domain
            .types
            .iter()
            .map(|t| (t.name.as_str(), &t.parent))
            .collect();
        let mut type_objects: HashMap<&str, Vec<ObjectId>> = HashMap::new();
        type_objects.insert(OBJECT, vec![]);
        for t in &domain.types {
            type_objects.insert(t.name.as_str(), vec![]);
        }
        for (i, t) in all.iter().enumerate() {
            let mut stack: Vec<&str> = t.ty.names().iter().map(|s| s.as_str()).collect();
            let mut seen: HashSet<&str> = HashSet::new();
            while let Some(ty) = stack.pop() {
                if !seen.insert(ty) {
                    continue;
                }
                if let Some(v) = type_objects.get_mut(ty) {
                    v.push(i as u32);
                }
                if let Some(p) = parents.get(ty) {
                    stack.extend(p.names().iter().map(|s| s.as_str()));
                }
            }
            if !seen.contains(OBJECT)
                && let Some(v) = type_objects.get_mut(OBJECT)
            {
                v.push(i as u32);
            }
        }
        let g_objects = &objects;
        let pred_set: HashSet<&str> = domain.predicates.iter().map(|p| p.name.as_str()).collect();
        let names = Names {
            objects: g_objects,
            predicates: &pred_set,
        };
        for a in &domain.actions {
            let mut scope: Vec<&str> = a.params.iter().map(|p| p.name.as_str()).collect();
            names.formula(&a.precondition, &mut scope, &a.name)?;
            names.effect(&a.effect, &mut scope, &a.name)?;
        }
        for f in &problem.init {
            names.atom(
                &f.predicate,
                f.args.iter().map(|o| Term::Const(o.clone())),
                &[],
                "init",
            )?;
        }
        names.formula(&problem.goal, &mut vec![], "goal")?;
        let predicates: HashMap<&str, u32> = domain
            .predicates
            .iter()
            .enumerate()
            .map(|(i, p)| (p.name.as_str(), i as u32))
            .collect();
        let mut fluent = vec![false; domain.predicates.len()];
        fn mark(e: &Effect, preds: &HashMap<&str, u32>, fluent: &mut [bool]) {
            match e {
                Effect::Add(a) | Effect::Del(a) => {
                    fluent[preds[a.predicate.as_str()] as usize] = true
                }
                Effect::And(v) => v.iter().for_each(|e| mark(e, preds, fluent)),
                Effect::Forall(_, e) | Effect::When(_, e) => mark(e, preds, fluent),
                Effect::IncreaseCost(_) => {}
            }
        }
        for a in &domain.actions {
            mark(&a.effect, &predicates, &mut fluent);
        }
        Ok(Grounder {
            objects,
            type_objects,
            predicates,
            fluent,
            statics: HashSet::new(),
            atoms: HashMap::new(),
            atom_list: vec![],
            key: vec![],
        })
    }

    fn intern(&mut self, p: u32, args: &[u32]) -> u32 {
        self.key.clear();
        self.key.push(p);
        self.key.extend_from_slice(args);
        if let Some(&a) = self.atoms.get(&self.key[..]) {
            return a;
        }
        let id = self.atom_list.len() as u32;
        let k: Box<[u32]> = self.key.clone().into_boxed_slice();
        self.atoms.insert(k.clone(), id);
        self.atom_list.push(k);
        id
    }

    fn domain_of(&self, ty: &TypeRef) -> Arc<[ObjectId]> {
        let mut v: Vec<ObjectId> = ty
            .names()
            .iter()
            .flat_map(|n| {
                self.type_objects
                    .get(n.as_str())
                    .into_iter()
                    .flatten()
                    .copied()
            })
            .collect();
        v.sort_unstable();
        v.dedup();
        v.into()
    }

    fn schema(&mut self, a: &ast::Action) -> Result<Schema, GroundError> {
        let params: Vec<(String, Arc<[ObjectId]>)> = a
            .params
            .iter()
            .map(|p| (p.name.clone(), self.domain_of(&p.ty)))
            .collect();
        let mut scope: Vec<(String, u16)> = params
            .iter()
            .enumerate()
            .map(|(i, (n, _))| (n.clone(), i as u16))
            .collect();
        let mut next = scope.len();
        let pre_text: Vec<Formula> = a.precondition.conjuncts().to_vec();
        let mut pre = vec![];
        for f in &pre_text {
            pre.push(self.lf(f, false, &mut scope, &mut next));
        }
        let effect = self.le(&a.effect, &mut scope, &mut next);
        if next > u16::MAX as usize {
            return Err(GroundError::TooMany {
                what: "variables in one action",
                count: next,
                limit: u16::MAX as usize,
            });
        }
        Ok(Schema {
            name: a.name.clone(),
            params,
            pre_text,
            pre,
            effect,
            vars: next,
        })
    }

    /// Compiles a closed formula (a goal conjunct): returns it and its variable count.
    fn compile_closed(&self, f: &Formula) -> (LF, usize) {
        let mut scope = vec![];
        let mut next = 0;
        let lf = self.lf(f, false, &mut scope, &mut next);
        (lf, next)
    }

    fn term(&self, t: &Term, scope: &[(String, u16)]) -> LTerm {
        match t {
            Term::Var(v) => LTerm::Var(
                scope
                    .iter()
                    .rev()
                    .find(|(n, _)| n == v)
                    .map(|(_, i)| *i)
                    .expect("`Names` checked that every variable is in scope"),
            ),
            Term::Const(c) => LTerm::Obj(self.objects[c.as_str()]),
        }
    }

    fn qvars(
        &self,
        vars: &[ast::Typed],
        scope: &mut Vec<(String, u16)>,
        next: &mut usize,
    ) -> QVars {
        vars.iter()
            .map(|v| {
                let i = *next as u16;
                *next += 1;
                scope.push((v.name.clone(), i));
                (i, self.domain_of(&v.ty))
            })
            .collect()
    }

    /// Compiles `f` (negated when `neg`) into negation normal form.
    fn lf(&self, f: &Formula, neg: bool, scope: &mut Vec<(String, u16)>, next: &mut usize) -> LF {
        match f {
            Formula::Atom(a) => LF::Atom(
                !neg,
                self.predicates[a.predicate.as_str()],
                a.args.iter().map(|t| self.term(t, scope)).collect(),
            ),
            Formula::Eq(a, b) => LF::Eq(!neg, self.term(a, scope), self.term(b, scope)),
            Formula::Not(x) => self.lf(x, !neg, scope, next),
            Formula::And(v) | Formula::Or(v) => {
                let items = v.iter().map(|x| self.lf(x, neg, scope, next)).collect();
                if matches!(f, Formula::And(_)) != neg {
                    LF::And(items)
                } else {
                    LF::Or(items)
                }
            }
            Formula::Imply(a, b) => {
                // a → b  ≡  ¬a ∨ b;  ¬(a → b)  ≡  a ∧ ¬b
                let x = self.lf(a, !neg, scope, next);
                let y = self.lf(b, neg, scope, next);
                if neg {
                    LF::And(vec![x, y])
                } else {
                    LF::Or(vec![x, y])
                }
            }
            Formula::Exists(vars, body) | Formula::Forall(vars, body) => {
                let n = scope.len();
                let q = self.qvars(vars, scope, next);
                let b = Box::new(self.lf(body, neg, scope, next));
                scope.truncate(n);
                if matches!(f, Formula::Exists(..)) != neg {
                    LF::Exists(q, b)
                } else {
                    LF::Forall(q, b)
                }
            }
        }
    }

    fn le(&self, e: &Effect, scope: &mut Vec<(String, u16)>, next: &mut usize) -> LE {
        match e {
            Effect::Add(a) | Effect::Del(a) => LE::Lit(
                matches!(e, Effect::Add(_)),
                self.predicates[a.predicate.as_str()],
                a.args.iter().map(|t| self.term(t, scope)).collect(),
            ),
            Effect::And(v) => LE::And(v.iter().map(|x| self.le(x, scope, next)).collect()),
            Effect::Forall(vars, body) => {
                let n = scope.len();
                let q = self.qvars(vars, scope, next);
                let b = Box::new(self.le(body, scope, next));
                scope.truncate(n);
                LE::Forall(q, b)
            }
            Effect::When(c, body) => {
                let c = self.lf(c, false, scope, next);
                LE::When(c, Box::new(self.le(body, scope, next)))
            }
            Effect::IncreaseCost(_) => LE::And(vec![]),
        }
    }

    fn value(t: LTerm, b: &[u32]) -> u32 {
        match t {
            LTerm::Var(v) => b[v as usize],
            LTerm::Obj(o) => o,
        }
    }

    /// Grounds a lifted formula under binding `b`: statics folded, fluents interned.
    fn ground_lf(&mut self, f: &LF, b: &mut Vec<u32>) -> G {
        match f {
            LF::Atom(pos, p, args) => {
                let vals: Vec<u32> = args.iter().map(|&t| Self::value(t, b)).collect();
                let g = if self.fluent[*p as usize] {
                    G::C(Cond::Fact(self.intern(*p, &vals)))
                } else {
                    self.key.clear();
                    self.key.push(*p);
                    self.key.extend(&vals);
                    if self.statics.contains(&self.key[..]) {
                        G::True
                    } else {
                        G::False
                    }
                };
                if *pos { g } else { negate_literal(g) }
            }
            LF::Eq(pos, x, y) => {
                if (Self::value(*x, b) == Self::value(*y, b)) == *pos {
                    G::True
                } else {
                    G::False
                }
            }
            LF::And(v) => {
                let mut items = Vec::with_capacity(v.len());
                for x in v {
                    let g = self.ground_lf(x, b);
                    if matches!(g, G::False) {
                        return G::False;
                    }
                    items.push(g);
                }
                g_and(items)
            }
            LF::Or(v) => {
                let mut items = Vec::with_capacity(v.len());
                for x in v {
                    let g = self.ground_lf(x, b);
                    if matches!(g, G::True) {
                        return G::True;
                    }
                    items.push(g);
                }
                g_or(items)
            }
            LF::Exists(q, body) | LF::Forall(q, body) => {
                let exists = matches!(f, LF::Exists(..));
                let mut items = vec![];
                let mut stop = false;
                self.each_binding(q, 0, b, &mut |me, b| {
                    if stop {
                        return;
                    }
                    let g = me.ground_lf(body, b);
                    match (&g, exists) {
                        (G::True, true) | (G::False, false) => stop = true,
                        _ => {}
                    }
                    items.push(g);
                });
                if exists { g_or(items) } else { g_and(items) }
            }
        }
    }

    /// Calls `k` with `b` extended by every combination of the quantified variables.
    fn each_binding(
        &mut self,
        q: &QVars,
        i: usize,
        b: &mut Vec<u32>,
        k: &mut dyn FnMut(&mut Self, &mut Vec<u32>),
    ) {
        if i == q.len() {
            k(self, b);
            return;
        }
        let (v, dom) = (q[i].0 as usize, q[i].1.clone());
        for &o in dom.iter() {
            b[v] = o;
            self.each_binding(q, i + 1, b, k);
        }
    }

    fn ground_effect(&mut self, e: &LE, b: &mut Vec<u32>, target: Option<usize>, p: &mut Proto) {
        match e {
            LE::Lit(add, pred, args) => {
                let vals: Vec<u32> = args.iter().map(|&t| Self::value(t, b)).collect();
                let a = self.intern(*pred, &vals);
                let (adds, dels) = match target {
                    None => (&mut p.add, &mut p.del),
                    Some(i) => {
                        let c = &mut p.ceffs[i];
                        (&mut c.1, &mut c.2)
                    }
                };
                if *add { adds.push(a) } else { dels.push(a) }
            }
            LE::And(v) => {
                for x in v {
                    self.ground_effect(x, b, target, p);
                }
            }
            LE::Forall(q, body) => {
                self.each_binding(q, 0, b, &mut |me, b| me.ground_effect(body, b, target, p));
            }
            LE::When(c, body) => {
                let gc = self.ground_lf(c, b);
                let cond = match target {
                    None => gc,
                    Some(i) => g_and([p.ceffs[i].0.clone(), gc]),
                };
                match cond {
                    G::False => {}
                    G::True if target.is_none() => self.ground_effect(body, b, None, p),
                    cond => {
                        p.ceffs.push((cond, vec![], vec![]));
                        let i = p.ceffs.len() - 1;
                        self.ground_effect(body, b, Some(i), p);
                    }
                }
            }
        }
    }

    /// The parameter bindings of schema `s` that pass its static literals (and types).
    fn bindings(&mut self, s: &Schema) -> Vec<Vec<u32>> {
        // Top-level literals decidable from `:init` alone, by the parameter that
        // completes them (0: none needed).
        let k = s.params.len();
        let mut checks: Vec<Vec<&LF>> = vec![vec![]; k + 1];
        for lf in &s.pre {
            let flat: Vec<&LF> = match lf {
                LF::And(v) => v.iter().collect(),
                x => vec![x],
            };
            for x in flat {
                let (terms, ok): (Vec<LTerm>, bool) = match x {
                    LF::Atom(_, p, args) => (args.clone(), !self.fluent[*p as usize]),
                    LF::Eq(_, a, b) => (vec![*a, *b], true),
                    _ => (vec![], false),
                };
                if !ok {
                    continue;
                }
                let depth = terms
                    .iter()
                    .filter_map(|t| match t {
                        LTerm::Var(v) => Some(*v as usize + 1),
                        LTerm::Obj(_) => None,
                    })
                    .max()
                    .unwrap_or(0);
                if depth <= k {
                    checks[depth].push(x);
                }
            }
        }
        let mut out = vec![];
        let mut b = vec![0u32; s.vars.max(k)];
        self.bind(s, 0, &checks, &mut b, &mut out);
        out
    }

    fn passes(&mut self, checks: &[&LF], b: &mut Vec<u32>) -> bool {
        checks
            .iter()
            .all(|lf| !matches!(self.ground_lf(lf, b), G::False))
    }

    fn bind(
        &mut self,
        s: &Schema,
        i: usize,
        checks: &[Vec<&LF>],
        b: &mut Vec<u32>,
        out: &mut Vec<Vec<u32>>,
    ) {
        if i == 0 && !self.passes(&checks[0], b) {
            return;
        }
        if i == s.params.len() {
            out.push(b[..i].to_vec());
            return;
        }
        let dom = s.params[i].1.clone();
        for &o in dom.iter() {
            b[i] = o;
            if self.passes(&checks[i + 1], b) {
                self.bind(s, i + 1, checks, b, out);
            }
        }
    }
}

/// Checks that every name of an AST resolves, so that grounding an AST built by hand
/// (not by the parser, which checks this with positions) cannot panic.
struct Names<'n, 'a> {
    objects: &'n HashMap<&'a str, ObjectId>,
    predicates: &'n HashSet<&'a str>,
}

impl<'a> Names<'_, 'a> {
    fn undeclared(what: &'static str, name: &str, context: &str) -> GroundError {
        GroundError::Undeclared {
            what,
            name: name.into(),
            context: context.into(),
        }
    }

    fn atom(
        &self,
        pred: &str,
        args: impl Iterator<Item = Term>,
        scope: &[&str],
        context: &str,
    ) -> Result<(), GroundError> {
        if !self.predicates.contains(pred) {
            return Err(Self::undeclared("predicate", pred, context));
        }
        for t in args {
            self.term(&t, scope, context)?;
        }
        Ok(())
    }

    fn term(&self, t: &Term, scope: &[&str], context: &str) -> Result<(), GroundError> {
        match t {
            Term::Var(v) if !scope.contains(&v.as_str()) => {
                Err(Self::undeclared("variable", v, context))
            }
            Term::Const(c) if !self.objects.contains_key(c.as_str()) => {
                Err(Self::undeclared("object", c, context))
            }
            _ => Ok(()),
        }
    }

    fn formula(
        &self,
        f: &'a Formula,
        scope: &mut Vec<&'a str>,
        context: &str,
    ) -> Result<(), GroundError> {
        match f {
            Formula::Atom(a) => self.atom(&a.predicate, a.args.iter().cloned(), scope, context),
            Formula::Eq(a, b) => {
                self.term(a, scope, context)?;
                self.term(b, scope, context)
            }
            Formula::Not(x) => self.formula(x, scope, context),
            Formula::And(v) | Formula::Or(v) => {
                v.iter().try_for_each(|x| self.formula(x, scope, context))
            }
            Formula::Imply(a, b) => {
                self.formula(a, scope, context)?;
                self.formula(b, scope, context)
            }
            Formula::Exists(vars, x) | Formula::Forall(vars, x) => {
                let n = scope.len();
                scope.extend(vars.iter().map(|v| v.name.as_str()));
                let r = self.formula(x, scope, context);
                scope.truncate(n);
                r
            }
        }
    }

    fn effect(
        &self,
        e: &'a Effect,
        scope: &mut Vec<&'a str>,
        context: &str,
    ) -> Result<(), GroundError> {
        match e {
            Effect::Add(a) | Effect::Del(a) => {
                self.atom(&a.predicate, a.args.iter().cloned(), scope, context)
            }
            Effect::And(v) => v.iter().try_for_each(|x| self.effect(x, scope, context)),
            Effect::Forall(vars, x) => {
                let n = scope.len();
                scope.extend(vars.iter().map(|v| v.name.as_str()));
                let r = self.effect(x, scope, context);
                scope.truncate(n);
                r
            }
            Effect::When(c, x) => {
                self.formula(c, scope, context)?;
                self.effect(x, scope, context)
            }
            Effect::IncreaseCost(_) => Ok(()),
        }
    }
}

fn negate_literal(g: G) -> G {
    match g {
        G::True => G::False,
        G::False => G::True,
        G::C(Cond::Fact(a)) => G::C(Cond::NotFact(a)),
        G::C(c) => G::C(c), // only called on literals
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DOMAIN: &str = "(define (domain g) (:requirements :adl :typing)
      (:types room)
      (:predicates (at ?r - room) (door ?a ?b - room) (lit ?r - room))
      (:action go :parameters (?a ?b - room)
        :precondition (and (at ?a) (door ?a ?b) (not (= ?a ?b)))
        :effect (and (not (at ?a)) (at ?b)))
      (:action light :parameters (?r - room) :precondition (exists (?s - room) (and (at ?s) (door ?s ?r)))
        :effect (lit ?r)))";

    fn task() -> GroundTask {
        let d = Domain::parse(DOMAIN, "g.pddl").expect("parses");
        let p = Problem::parse(
            "(define (problem p) (:domain g) (:objects r1 r2 r3 r4 - room)
             (:init (at r1) (door r1 r2) (door r2 r1) (door r4 r3))
             (:goal (and (lit r1) (at r2) (lit r3))))",
            "p.pddl",
            &d,
        )
        .expect("parses");
        GroundTask::new(&d, &p).expect("grounds")
    }

    #[test]
    fn statics_prune_and_unreachable_atoms_fold() {
        let t = task();
        let names: Vec<String> = (0..t.operators.len()).map(|o| t.operator_name(o)).collect();
        // `door` is static: only r1→r2 and r2→r1; r3, r4 are never reached.
        assert_eq!(
            names,
            ["(go r1 r2)", "(go r2 r1)", "(light r1)", "(light r2)"]
        );
        let facts: Vec<String> = (0..t.facts.len() as u32).map(|f| t.fact_name(f)).collect();
        assert_eq!(facts, ["(at r1)", "(lit r1)", "(at r2)", "(lit r2)"]);
        // (lit r3) can never hold: its sub-goal is the condition that never holds.
        assert_eq!(t.goal[2], Condition::never());
        assert_eq!(t.goals_met(&t.init), 0);
        // `exists` over the static `door` became a plain fact list.
        let light = &t.operators[2];
        assert!(light.pre.is_literal_conjunction() && light.pre.neg.is_empty());
        let pre: Vec<String> = light.pre.pos.iter().map(|&f| t.fact_name(f)).collect();
        assert_eq!(pre, ["(at r2)"]);
    }

    #[test]
    fn tasks_can_be_shared_across_threads() {
        fn send_sync<T: Send + Sync>() {}
        send_sync::<GroundTask>();
    }

    #[test]
    fn hand_made_ast_with_undeclared_names_is_refused() {
        let d = Domain::parse(DOMAIN, "g.pddl").expect("parses");
        let mut p = Problem::parse(
            "(define (problem p) (:domain g) (:objects r1 - room) (:init) (:goal (at r1)))",
            "p.pddl",
            &d,
        )
        .expect("parses");
        p.goal = Formula::Atom(ast::Atom {
            predicate: "at".into(),
            args: vec![Term::Const("nowhere".into())],
        });
        let e = GroundTask::new(&d, &p).expect_err("undeclared").to_string();
        assert_eq!(e, "object `nowhere` is not declared (in `goal`)");
    }
}
