//! Plans: reading and writing them in the FD/VAL form `(move loc-1-1 loc-0-2)`, the
//! paper's form `move(loc-1-1:static, loc-0-2:static)` and the bare form of VirtualHome's
//! gold plans `walk_towards character shower`; and validating them on a `GroundTask`,
//! with the first step that fails, the precondition that fails it, and the sub-goals met.

use std::fmt::Write as _;
use std::path::Path;

use super::ast::{Formula, Term};
use super::error::PlanError;
use super::ground::{GroundTask, LF, LTerm, ObjectId};
use super::state::State;

/// One step as written: action and object names (lowercased), and its line (1-based).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Step {
    pub action: String,
    pub args: Vec<String>,
    pub line: usize,
}

impl Step {
    /// Reads one action in any of the three forms; `None` if `text` is none of them.
    pub fn parse(text: &str) -> Option<Step> {
        let t = text.trim();
        let (action, args): (&str, Vec<&str>) = if let Some(inner) = t.strip_prefix('(') {
            let inner = inner.strip_suffix(')')?;
            let mut it = inner.split_whitespace();
            (it.next()?, it.collect())
        } else if let Some(open) = t.find('(') {
            let inner = t[open + 1..].strip_suffix(')')?;
            let args = if inner.trim().is_empty() {
                vec![]
            } else {
                inner
                    .split(',')
                    .map(|a| a.trim().split(':').next().unwrap_or("").trim())
                    .collect()
            };
            (t[..open].trim(), args)
        } else {
            let mut it = t.split_whitespace();
            (it.next()?, it.collect())
        };
        let ok = |s: &str| !s.is_empty() && !s.contains(['(', ')', ',', ':', ' ']);
        if !ok(action) || !args.iter().all(|a| ok(a)) {
            return None;
        }
        Some(Step {
            action: action.to_lowercase(),
            args: args.iter().map(|a| a.to_lowercase()).collect(),
            line: 0,
        })
    }
}

/// Reads a plan, one action per line; empty lines and `;` comments (FD's `; cost = ...`)
/// are skipped. `file` names the source in errors.
pub fn parse_plan(text: &str, file: &str) -> Result<Vec<Step>, PlanError> {
    let mut steps = vec![];
    for (i, raw) in text.lines().enumerate() {
        let line = raw.split(';').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let mut s = Step::parse(line).ok_or_else(|| PlanError::Syntax {
            file: file.into(),
            line: i + 1,
            text: line.into(),
        })?;
        s.line = i + 1;
        steps.push(s);
    }
    Ok(steps)
}

/// Reads a plan file (see `parse_plan`).
pub fn read_plan(path: &Path) -> Result<Vec<Step>, PlanError> {
    let text = std::fs::read_to_string(path).map_err(|source| PlanError::Io {
        path: path.display().to_string(),
        source,
    })?;
    parse_plan(&text, &path.display().to_string())
}

/// A step resolved against a task: schema index and object ids.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Resolved {
    pub schema: u32,
    pub args: Vec<ObjectId>,
}

impl GroundTask {
    /// Checks a step's action, arity, objects and their types; `file` names the plan.
    pub fn resolve(&self, step: &Step, file: &str) -> Result<Resolved, PlanError> {
        let schema = self
            .schema_index(&step.action)
            .ok_or_else(|| PlanError::UnknownAction {
                file: file.into(),
                line: step.line,
                name: step.action.clone(),
            })?;
        let s = &self.schemas[schema as usize];
        if s.params.len() != step.args.len() {
            return Err(PlanError::Arity {
                file: file.into(),
                line: step.line,
                name: step.action.clone(),
                expected: s.params.len(),
                found: step.args.len(),
            });
        }
        let mut args = Vec::with_capacity(step.args.len());
        for (i, a) in step.args.iter().enumerate() {
            let o = self.object_id(a).ok_or_else(|| PlanError::UnknownObject {
                file: file.into(),
                line: step.line,
                name: a.clone(),
            })?;
            if s.params[i].1.binary_search(&o).is_err() {
                return Err(PlanError::WrongType {
                    file: file.into(),
                    line: step.line,
                    action: step.action.clone(),
                    index: i + 1,
                    object: a.clone(),
                    expected: self.param_type(schema, i),
                });
            }
            args.push(o);
        }
        Ok(Resolved { schema, args })
    }

    fn param_type(&self, schema: u32, i: usize) -> String {
        self.schema_param_types[schema as usize][i].clone()
    }

    /// `(name arg ...)` of a resolved step.
    pub fn fd_form(&self, r: &Resolved) -> String {
        let mut s = format!("({}", self.schemas[r.schema as usize].name);
        for &a in &r.args {
            s.push(' ');
            s.push_str(&self.objects[a as usize]);
        }
        s.push(')');
        s
    }

    /// The paper's `name(arg:type, ...)` of a resolved step.
    pub fn paper_form(&self, r: &Resolved) -> String {
        let mut s = format!("{}(", self.schemas[r.schema as usize].name);
        for (i, &a) in r.args.iter().enumerate() {
            if i > 0 {
                s.push_str(", ");
            }
            let _ = write!(
                s,
                "{}:{}",
                self.objects[a as usize], self.object_types[a as usize]
            );
        }
        s.push(')');
        s
    }

    /// Validates `plan` from the initial state; `file` names the plan in messages. The
    /// run ends at the first step that cannot be executed: one that names an unknown
    /// action or object, or a wrongly typed one, or whose precondition does not hold.
    pub fn validate(&self, plan: &[Step], file: &str) -> Validation {
        let mut state = self.init.clone();
        let mut next = state.clone();
        let mut failure = None;
        let mut applied = 0;
        for (i, step) in plan.iter().enumerate() {
            let r = match self.resolve(step, file) {
                Ok(r) => r,
                Err(e) => {
                    failure = Some(StepFailure {
                        index: i,
                        line: step.line,
                        action: written(step),
                        reason: Failure::Unresolved(e.to_string()),
                    });
                    break;
                }
            };
            let op = self
                .operator(r.schema, &r.args)
                .filter(|&o| self.operators[o].applicable(&state));
            match op {
                Some(o) => {
                    self.operators[o].apply_into(&state, &mut next);
                    std::mem::swap(&mut state, &mut next);
                    applied += 1;
                }
                None => {
                    failure = Some(StepFailure {
                        index: i,
                        line: step.line,
                        action: self.fd_form(&r),
                        reason: Failure::Precondition(self.failing_conjunct(&r, &state)),
                    });
                    break;
                }
            }
        }
        let goals: Vec<(String, bool)> = self
            .goal
            .iter()
            .zip(&self.goal_text)
            .map(|(c, t)| (t.to_string(), c.holds(&state)))
            .collect();
        Validation {
            steps: plan.len(),
            applied,
            failure,
            goal_reached: self.is_goal(&state),
            goals,
            state,
        }
    }

    /// The first top-level conjunct of the step's precondition that does not hold in `s`,
    /// printed with the step's objects in place of the parameters.
    fn failing_conjunct(&self, r: &Resolved, s: &State) -> String {
        let schema = &self.schemas[r.schema as usize];
        let mut b = vec![0; schema.vars];
        b[..r.args.len()].copy_from_slice(&r.args);
        for (lf, text) in schema.pre.iter().zip(&schema.pre_text) {
            if !self.eval_lifted(lf, &mut b, s) {
                let names: Vec<(&str, &str)> = schema
                    .params
                    .iter()
                    .zip(&r.args)
                    .map(|((n, _), &o)| (n.as_str(), self.objects[o as usize].as_str()))
                    .collect();
                return substitute(text, &names).to_string();
            }
        }
        // Every conjunct holds but grounding has no applicable operator: this would be
        // a grounding bug (the state is reachable); say so rather than hide it.
        "(none: the precondition holds, but grounding pruned this action)".into()
    }

    /// Evaluates a lifted formula under binding `b` in `s` (atoms folded away by grounding
    /// take their constant value).
    fn eval_lifted(&self, f: &LF, b: &mut Vec<u32>, s: &State) -> bool {
        let val = |t: &LTerm, b: &[u32]| match t {
            LTerm::Var(v) => b[*v as usize],
            LTerm::Obj(o) => *o,
        };
        match f {
            LF::Atom(pos, p, args) => {
                let mut key = Vec::with_capacity(args.len() + 1);
                key.push(*p);
                key.extend(args.iter().map(|t| val(t, b)));
                self.atom_holds(&key, s) == *pos
            }
            LF::Eq(pos, x, y) => (val(x, b) == val(y, b)) == *pos,
            LF::And(v) => v.iter().all(|x| self.eval_lifted(x, b, s)),
            LF::Or(v) => v.iter().any(|x| self.eval_lifted(x, b, s)),
            LF::Exists(q, body) | LF::Forall(q, body) => {
                let exists = matches!(f, LF::Exists(..));
                self.eval_quantified(q, 0, body, exists, b, s)
            }
        }
    }

    fn eval_quantified(
        &self,
        q: &super::ground::QVars,
        i: usize,
        body: &LF,
        exists: bool,
        b: &mut Vec<u32>,
        s: &State,
    ) -> bool {
        if i == q.len() {
            return self.eval_lifted(body, b, s);
        }
        let (v, dom) = (q[i].0 as usize, &q[i].1);
        for &o in dom.iter() {
            b[v] = o;
            if self.eval_quantified(q, i + 1, body, exists, b, s) == exists {
                return exists;
            }
        }
        !exists
    }
}

/// Replaces parameters by objects in a formula, for messages.
fn substitute(f: &Formula, names: &[(&str, &str)]) -> Formula {
    let t = |x: &Term| match x {
        Term::Var(v) => names
            .iter()
            .find(|(n, _)| n == v)
            .map(|(_, o)| Term::Const((*o).to_string()))
            .unwrap_or_else(|| x.clone()),
        c => c.clone(),
    };
    let sub = |x: &Formula| Box::new(substitute(x, names));
    match f {
        Formula::Atom(a) => Formula::Atom(super::ast::Atom {
            predicate: a.predicate.clone(),
            args: a.args.iter().map(t).collect(),
        }),
        Formula::Eq(a, b) => Formula::Eq(t(a), t(b)),
        Formula::Not(x) => Formula::Not(sub(x)),
        Formula::And(v) => Formula::And(v.iter().map(|x| substitute(x, names)).collect()),
        Formula::Or(v) => Formula::Or(v.iter().map(|x| substitute(x, names)).collect()),
        Formula::Imply(a, b) => Formula::Imply(sub(a), sub(b)),
        Formula::Exists(v, x) => Formula::Exists(v.clone(), sub(x)),
        Formula::Forall(v, x) => Formula::Forall(v.clone(), sub(x)),
    }
}

/// `(name arg ...)` of a step as written.
fn written(s: &Step) -> String {
    let mut out = format!("({}", s.action);
    for a in &s.args {
        out.push(' ');
        out.push_str(a);
    }
    out.push(')');
    out
}

/// Why a step could not be executed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Failure {
    /// Unknown action or object, wrong arity or type: the message of the `PlanError`.
    Unresolved(String),
    /// The first precondition conjunct that does not hold, objects substituted.
    Precondition(String),
}

/// The first step that could not be executed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StepFailure {
    /// 0-based index in the plan.
    pub index: usize,
    /// Its line in the plan text (as set in `Step::line`).
    pub line: usize,
    /// The step in FD form.
    pub action: String,
    pub reason: Failure,
}

/// The outcome of running a plan.
#[derive(Debug, Clone)]
pub struct Validation {
    pub steps: usize,
    /// Steps applied before the first failure (all of them when none failed).
    pub applied: usize,
    pub failure: Option<StepFailure>,
    /// Whether the goal holds in the last state reached.
    pub goal_reached: bool,
    /// Each top-level goal conjunct and whether it holds in the last state reached.
    pub goals: Vec<(String, bool)>,
    /// The last state reached.
    pub state: State,
}

impl Validation {
    /// Every step executed and the goal holds: the paper's success.
    pub fn valid(&self) -> bool {
        self.failure.is_none() && self.goal_reached
    }

    /// How many top-level goal conjuncts hold (numerator of CGC).
    pub fn goals_met(&self) -> usize {
        self.goals.iter().filter(|g| g.1).count()
    }
}

impl std::fmt::Display for Validation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.failure {
            Some(x) => match &x.reason {
                Failure::Precondition(p) => writeln!(
                    f,
                    "step {} (line {}) {} is not applicable: {p} does not hold",
                    x.index + 1,
                    x.line,
                    x.action,
                )?,
                Failure::Unresolved(e) => writeln!(
                    f,
                    "step {} (line {}) {} cannot be executed: {e}",
                    x.index + 1,
                    x.line,
                    x.action,
                )?,
            },
            None => writeln!(f, "all {} steps applicable", self.steps)?,
        }
        writeln!(
            f,
            "goal {} ({} of {} sub-goals hold)",
            if self.goal_reached {
                "reached"
            } else {
                "not reached"
            },
            self.goals_met(),
            self.goals.len()
        )?;
        for (g, ok) in &self.goals {
            writeln!(f, "  [{}] {g}", if *ok { "x" } else { " " })?;
        }
        write!(
            f,
            "{}",
            if self.valid() {
                "plan valid"
            } else {
                "plan invalid"
            }
        )
    }
}
