//! Recursive-descent parser from tokens to the checked AST. It checks what can be checked
//! against the declarations (types, predicates, arities, variables in scope, duplicates)
//! while it reads, so that an error points at the token that caused it.
//!
//! Requirements are recorded, not enforced: real files use more than they declare
//! (VirtualHome's domain says `:typing` and uses `forall`, `when`, `exists`, `or`), and
//! Fast Downward accepts them too. Numeric fluents are refused except `:action-costs`.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use super::ast::*;
use super::error::{ParseError, Pos};
use super::lexer::{Tok, Tokens, lex};

/// Nesting deeper than this is refused (instead of overflowing the stack).
const MAX_DEPTH: usize = 200;

/// Requirements this engine implements (others are refused with their position).
const SUPPORTED: &[&str] = &[
    ":strips",
    ":typing",
    ":negative-preconditions",
    ":disjunctive-preconditions",
    ":equality",
    ":existential-preconditions",
    ":universal-preconditions",
    ":quantified-preconditions",
    ":conditional-effects",
    ":adl",
    ":action-costs",
];

type Result<T> = std::result::Result<T, ParseError>;

impl Domain {
    /// Parses domain text; `file` is the name errors will carry.
    pub fn parse(src: &str, file: &str) -> Result<Domain> {
        let file: Arc<str> = file.into();
        let toks = lex(&file, src)?;
        let mut p = Parser::new(&toks);
        let d = p.domain()?;
        p.end()?;
        Ok(d)
    }

    /// Reads and parses a domain file.
    pub fn from_file(path: &Path) -> Result<Domain> {
        Domain::parse(&read(path)?, &path.display().to_string())
    }
}

impl Problem {
    /// Parses problem text against its (already parsed) domain.
    pub fn parse(src: &str, file: &str, domain: &Domain) -> Result<Problem> {
        let file: Arc<str> = file.into();
        let toks = lex(&file, src)?;
        let mut p = Parser::new(&toks);
        let prob = p.problem(domain)?;
        p.end()?;
        Ok(prob)
    }

    /// Reads and parses a problem file against its domain.
    pub fn from_file(path: &Path, domain: &Domain) -> Result<Problem> {
        Problem::parse(&read(path)?, &path.display().to_string(), domain)
    }
}

fn read(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|source| ParseError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// A comma-separated list of at most a few names, for "expected one of ..." messages.
fn known<'a>(names: impl Iterator<Item = &'a str>) -> String {
    let names: Vec<&str> = names.collect();
    let mut s = names
        .iter()
        .take(12)
        .copied()
        .collect::<Vec<_>>()
        .join(", ");
    if names.len() > 12 {
        s.push_str(&format!(", ... {} in all", names.len()));
    }
    if s.is_empty() { "none".into() } else { s }
}

/// What a name in a formula may refer to.
enum Names<'a> {
    /// In a domain: its constants; other names are recorded as free.
    Domain {
        constants: &'a HashMap<String, Pos>,
        free: &'a mut Vec<(String, Pos)>,
    },
    /// In a problem: constants and objects.
    Problem(&'a HashMap<String, usize>),
}

struct Parser<'t> {
    t: &'t Tokens,
    i: usize,
    depth: usize,
    /// How many `forall`/`when` effects enclose the current one (costs must be outside).
    conditional: usize,
}

impl<'t> Parser<'t> {
    fn new(t: &'t Tokens) -> Self {
        Parser {
            t,
            i: 0,
            depth: 0,
            conditional: 0,
        }
    }

    fn pos(&self) -> Pos {
        self.t.pos(self.i)
    }

    fn peek(&self) -> Option<&'t Tok> {
        self.t.toks.get(self.i).map(|t| &t.tok)
    }

    fn found(&self) -> String {
        match self.peek() {
            Some(Tok::Open) => "`(`".into(),
            Some(Tok::Close) => "`)`".into(),
            Some(Tok::Sym(s)) => format!("`{s}`"),
            None => "the end of input".into(),
        }
    }

    fn fail<T>(&self, expected: &str) -> Result<T> {
        Err(match self.peek() {
            None => ParseError::Truncated {
                pos: self.pos(),
                expected: expected.into(),
            },
            Some(_) => ParseError::Unexpected {
                pos: self.pos(),
                found: self.found(),
                expected: expected.into(),
            },
        })
    }

    fn open(&mut self, expected: &str) -> Result<()> {
        if self.peek() == Some(&Tok::Open) {
            self.depth += 1;
            if self.depth > MAX_DEPTH {
                return Err(ParseError::Unsupported {
                    pos: self.pos(),
                    found: "`(`".into(),
                    why: "nesting deeper than 200 levels",
                });
            }
            self.i += 1;
            Ok(())
        } else {
            self.fail(expected)
        }
    }

    fn close(&mut self, expected: &str) -> Result<()> {
        if self.peek() == Some(&Tok::Close) {
            self.depth -= 1;
            self.i += 1;
            Ok(())
        } else {
            self.fail(expected)
        }
    }

    fn at_close(&self) -> bool {
        self.peek() == Some(&Tok::Close)
    }

    /// The next symbol, with its position.
    fn sym(&mut self, expected: &str) -> Result<(String, Pos)> {
        match self.peek() {
            Some(Tok::Sym(s)) => {
                let p = self.pos();
                self.i += 1;
                Ok((s.clone(), p))
            }
            _ => self.fail(expected),
        }
    }

    /// Consumes the symbol `word` or fails.
    fn keyword(&mut self, word: &str) -> Result<Pos> {
        match self.peek() {
            Some(Tok::Sym(s)) if s == word => {
                let p = self.pos();
                self.i += 1;
                Ok(p)
            }
            _ => self.fail(&format!("`{word}`")),
        }
    }

    /// A name that is not a variable, keyword or `-`.
    fn name(&mut self, expected: &str) -> Result<(String, Pos)> {
        match self.peek() {
            Some(Tok::Sym(s)) if is_name(s) => self.sym(expected),
            _ => self.fail(expected),
        }
    }

    fn end(&self) -> Result<()> {
        if self.peek().is_some() {
            self.fail("the end of input after the closing `)` of `define`")
        } else {
            Ok(())
        }
    }

    /// Skips `define` header: `(define (KIND name)`.
    fn header(&mut self, kind: &str) -> Result<String> {
        self.open("`(define`")?;
        self.keyword("define")?;
        self.open(&format!("`({kind} NAME)`"))?;
        self.keyword(kind)?;
        let (name, _) = self.name(&format!("the {kind}'s name"))?;
        self.close("`)` after the name")?;
        Ok(name)
    }

    /// `(:section` — returns the section keyword.
    fn section(&mut self, expected: &str) -> Result<(String, Pos)> {
        self.open(expected)?;
        match self.peek() {
            Some(Tok::Sym(s)) if s.starts_with(':') => self.sym(expected),
            _ => self.fail(expected),
        }
    }

    fn domain(&mut self) -> Result<Domain> {
        let name = self.header("domain")?;
        let mut d = Domain {
            name,
            requirements: vec![],
            types: vec![],
            constants: vec![],
            predicates: vec![],
            functions: vec![],
            actions: vec![],
            free_names: vec![],
        };
        let mut types: HashMap<String, Pos> = HashMap::new();
        let mut constants: HashMap<String, Pos> = HashMap::new();
        let mut preds: HashMap<String, Pos> = HashMap::new();
        let mut actions: HashMap<String, Pos> = HashMap::new();
        while !self.at_close() {
            let (sec, spos) =
                self.section("a domain section such as `(:predicates` or `(:action`")?;
            match sec.as_str() {
                ":requirements" => {
                    while !self.at_close() {
                        let (r, p) = self.sym("a requirement such as `:strips`")?;
                        if !SUPPORTED.contains(&r.as_str()) {
                            return Err(ParseError::Unsupported {
                                pos: p,
                                found: format!("`{r}`"),
                                why: "supported: STRIPS, typing, ADL and its parts, action costs",
                            });
                        }
                        d.requirements.push(r);
                    }
                }
                ":types" => {
                    for (t, p, parent, _) in self.typed_names(false)? {
                        if t == OBJECT {
                            continue;
                        }
                        if let Some(first) = types.get(&t) {
                            return Err(dup(p, "type", t, first));
                        }
                        types.insert(t.clone(), p);
                        d.types.push(TypeDecl { name: t, parent });
                    }
                    // A parent named but not declared is declared implicitly under `object`.
                    let parents: Vec<String> = d
                        .types
                        .iter()
                        .flat_map(|t| t.parent.names().to_vec())
                        .collect();
                    for n in parents {
                        if n != OBJECT && !types.contains_key(&n) {
                            types.insert(n.clone(), spos.clone());
                            d.types.push(TypeDecl {
                                name: n,
                                parent: TypeRef::Name(OBJECT.into()),
                            });
                        }
                    }
                }
                ":constants" => {
                    for (c, p, ty, tpos) in self.typed_names(false)? {
                        check_type(&ty, &types, &tpos)?;
                        if let Some(first) = constants.get(&c) {
                            return Err(dup(p, "constant", c, first));
                        }
                        constants.insert(c.clone(), p);
                        d.constants.push(Typed { name: c, ty });
                    }
                }
                ":predicates" => {
                    while !self.at_close() {
                        let (sig, p) = self.signature(&types)?;
                        if let Some(first) = preds.get(&sig.name) {
                            return Err(dup(p, "predicate", sig.name, first));
                        }
                        preds.insert(sig.name.clone(), p);
                        d.predicates.push(sig);
                    }
                }
                ":functions" => {
                    while !self.at_close() {
                        let (sig, _) = self.signature(&types)?;
                        if self.peek() == Some(&Tok::Sym("-".into())) {
                            self.i += 1;
                            self.keyword("number")?;
                        }
                        d.functions.push(sig);
                    }
                }
                ":action" => {
                    let (name, p) = self.name("the action's name")?;
                    if let Some(first) = actions.get(&name) {
                        return Err(dup(p, "action", name, first));
                    }
                    actions.insert(name.clone(), p);
                    let mut free = std::mem::take(&mut d.free_names);
                    let a = self.action(name, &d, &types, &constants, &mut free)?;
                    d.free_names = free;
                    d.actions.push(a);
                    continue; // `action` consumed its closing parenthesis
                }
                _ => {
                    return Err(ParseError::Unsupported {
                        pos: spos,
                        found: format!("`{sec}`"),
                        why: "domain sections: :requirements :types :constants :predicates :functions :action",
                    });
                }
            }
            self.close("`)` closing the section")?;
        }
        self.close("`)` closing `define`")?;
        Ok(d)
    }

    /// `(name ?a ?b - t ...)` of `:predicates` / `:functions`.
    fn signature(&mut self, types: &HashMap<String, Pos>) -> Result<(Signature, Pos)> {
        self.open("`(` starting a declaration `(name ?param - type ...)`")?;
        let (name, p) = self.name("a predicate name")?;
        let params = self.typed_vars(types)?;
        self.close("`)` closing the declaration")?;
        Ok((Signature { name, params }, p))
    }

    /// `a b - t c - (either u v) d` up to the closing parenthesis (not consumed).
    /// Names are variables (with `?`) when `vars`.
    fn typed_names(&mut self, vars: bool) -> Result<Vec<(String, Pos, TypeRef, Pos)>> {
        let what = if vars { "a variable `?name`" } else { "a name" };
        let mut out = vec![];
        let mut pending: Vec<(String, Pos)> = vec![];
        while !self.at_close() {
            if self.peek() == Some(&Tok::Sym("-".into())) {
                if pending.is_empty() {
                    return self.fail(what);
                }
                self.i += 1;
                let tpos = self.pos();
                let ty = self.type_ref()?;
                out.extend(
                    pending
                        .drain(..)
                        .map(|(n, p)| (n, p, ty.clone(), tpos.clone())),
                );
                continue;
            }
            let (s, p) = self.sym(what)?;
            let ok = if vars {
                s.len() > 1 && s.starts_with('?') && is_name(&s[1..])
            } else {
                is_name(&s)
            };
            if !ok {
                self.i -= 1;
                return self.fail(what);
            }
            let n = if vars { s[1..].to_string() } else { s };
            pending.push((n, p));
        }
        let obj = TypeRef::Name(OBJECT.into());
        out.extend(
            pending
                .into_iter()
                .map(|(n, p)| (n, p.clone(), obj.clone(), p)),
        );
        Ok(out)
    }

    fn type_ref(&mut self) -> Result<TypeRef> {
        if self.peek() == Some(&Tok::Open) {
            self.open("`(either`")?;
            self.keyword("either")?;
            let mut v = vec![];
            while !self.at_close() {
                v.push(self.name("a type name")?.0);
            }
            if v.is_empty() {
                return self.fail("a type name");
            }
            self.close("`)` closing `either`")?;
            Ok(TypeRef::Either(v))
        } else {
            Ok(TypeRef::Name(self.name("a type name or `(either`")?.0))
        }
    }

    /// Typed variables, each type checked, duplicates refused.
    fn typed_vars(&mut self, types: &HashMap<String, Pos>) -> Result<Vec<Typed>> {
        let list = self.typed_names(true)?;
        let mut seen: HashMap<&str, &Pos> = HashMap::new();
        for (n, p, ty, tpos) in &list {
            check_type(ty, types, tpos)?;
            if let Some(first) = seen.get(n.as_str()) {
                return Err(dup(p.clone(), "variable", format!("?{n}"), first));
            }
            seen.insert(n, p);
        }
        Ok(list
            .into_iter()
            .map(|(name, _, ty, _)| Typed { name, ty })
            .collect())
    }

    /// `:parameters (...) :precondition F :effect E)` after `(:action name`.
    fn action(
        &mut self,
        name: String,
        d: &Domain,
        types: &HashMap<String, Pos>,
        constants: &HashMap<String, Pos>,
        free: &mut Vec<(String, Pos)>,
    ) -> Result<Action> {
        let mut params = vec![];
        let mut precondition = Formula::And(vec![]);
        let mut effect = Effect::And(vec![]);
        let mut names = Names::Domain { constants, free };
        while !self.at_close() {
            let (k, p) = self.sym("`:parameters`, `:precondition`, `:effect` or `)`")?;
            match k.as_str() {
                ":parameters" => {
                    self.open("`(` starting the parameter list")?;
                    params = self.typed_vars(types)?;
                    self.close("`)` closing the parameter list")?;
                }
                ":precondition" => {
                    let mut scope: Vec<String> = params.iter().map(|t| t.name.clone()).collect();
                    precondition = self.formula(d, types, &mut scope, &mut names)?;
                }
                ":effect" => {
                    let mut scope: Vec<String> = params.iter().map(|t| t.name.clone()).collect();
                    effect = self.effect(d, types, &mut scope, &mut names)?;
                }
                _ => {
                    return Err(ParseError::Unexpected {
                        pos: p,
                        found: format!("`{k}`"),
                        expected: "`:parameters`, `:precondition` or `:effect`".into(),
                    });
                }
            }
        }
        self.close("`)` closing the action")?;
        Ok(Action {
            name,
            params,
            precondition,
            effect,
        })
    }

    /// An argument: `?var` in scope, or a name.
    fn term(&mut self, scope: &[String], names: &mut Names) -> Result<Term> {
        let (s, p) = self.sym("an argument (`?variable` or object)")?;
        if let Some(v) = s.strip_prefix('?') {
            if scope.iter().any(|x| x == v) {
                return Ok(Term::Var(v.to_string()));
            }
            return Err(ParseError::UndeclaredVariable { pos: p, name: s });
        }
        if !is_name(&s) {
            self.i -= 1;
            return self.fail("an argument (`?variable` or object)");
        }
        match names {
            Names::Domain { constants, free } => {
                if !constants.contains_key(&s) && !free.iter().any(|(n, _)| *n == s) {
                    free.push((s.clone(), p));
                }
            }
            Names::Problem(objects) => {
                if !objects.contains_key(&s) {
                    return Err(ParseError::UndeclaredObject { pos: p, name: s });
                }
            }
        }
        Ok(Term::Const(s))
    }

    /// `pred args...)` after the opening parenthesis, declaration and arity checked.
    fn atom_rest(
        &mut self,
        pred: String,
        ppos: Pos,
        d: &Domain,
        scope: &[String],
        names: &mut Names,
    ) -> Result<Atom> {
        let Some(sig) = d.predicate(&pred) else {
            return Err(ParseError::UndeclaredPredicate {
                pos: ppos,
                name: pred,
                known: known(d.predicates.iter().map(|p| p.name.as_str())),
            });
        };
        let mut args = vec![];
        while !self.at_close() {
            if self.peek() == Some(&Tok::Open) {
                return self.fail("an argument (`?variable` or object) or `)`");
            }
            args.push(self.term(scope, names)?);
        }
        if args.len() != sig.params.len() {
            return Err(ParseError::Arity {
                pos: ppos,
                name: pred,
                expected: sig.params.len(),
                found: args.len(),
            });
        }
        self.close("`)` closing the atom")?;
        Ok(Atom {
            predicate: pred,
            args,
        })
    }

    /// `(?x - t ...)` of a quantifier, pushed onto `scope`; returns how many were pushed.
    fn quantified(
        &mut self,
        types: &HashMap<String, Pos>,
        scope: &mut Vec<String>,
    ) -> Result<Vec<Typed>> {
        self.open("`(` starting the quantified variables")?;
        let vars = self.typed_vars(types)?;
        self.close("`)` closing the quantified variables")?;
        scope.extend(vars.iter().map(|v| v.name.clone()));
        Ok(vars)
    }

    fn formula(
        &mut self,
        d: &Domain,
        types: &HashMap<String, Pos>,
        scope: &mut Vec<String>,
        names: &mut Names,
    ) -> Result<Formula> {
        const WHAT: &str = "a formula: `(pred ...)`, `(and`, `(or`, `(not`, `(imply`, `(exists`, `(forall`, `(=` or `()`";
        self.open(WHAT)?;
        if self.at_close() {
            self.close(WHAT)?;
            return Ok(Formula::And(vec![]));
        }
        let (head, hpos) = self.sym(WHAT)?;
        let f = match head.as_str() {
            "and" | "or" => {
                let mut v = vec![];
                while !self.at_close() {
                    v.push(self.formula(d, types, scope, names)?);
                }
                if head == "and" {
                    Formula::And(v)
                } else {
                    Formula::Or(v)
                }
            }
            "not" => Formula::Not(Box::new(self.formula(d, types, scope, names)?)),
            "imply" => {
                let a = self.formula(d, types, scope, names)?;
                let b = self.formula(d, types, scope, names)?;
                Formula::Imply(Box::new(a), Box::new(b))
            }
            "exists" | "forall" => {
                let n = scope.len();
                let vars = self.quantified(types, scope)?;
                let body = self.formula(d, types, scope, names)?;
                scope.truncate(n);
                if head == "exists" {
                    Formula::Exists(vars, Box::new(body))
                } else {
                    Formula::Forall(vars, Box::new(body))
                }
            }
            "=" => {
                let a = self.term(scope, names)?;
                let b = self.term(scope, names)?;
                Formula::Eq(a, b)
            }
            _ if is_name(&head) => {
                return Ok(Formula::Atom(self.atom_rest(head, hpos, d, scope, names)?));
            }
            _ => {
                self.i -= 1;
                return self.fail(WHAT);
            }
        };
        self.close("`)` closing the formula")?;
        Ok(f)
    }

    fn effect(
        &mut self,
        d: &Domain,
        types: &HashMap<String, Pos>,
        scope: &mut Vec<String>,
        names: &mut Names,
    ) -> Result<Effect> {
        const WHAT: &str = "an effect: `(pred ...)`, `(not (pred ...))`, `(and`, `(forall`, `(when`, `(increase (total-cost) N)` or `()`";
        self.open(WHAT)?;
        if self.at_close() {
            self.close(WHAT)?;
            return Ok(Effect::And(vec![]));
        }
        let (head, hpos) = self.sym(WHAT)?;
        let e = match head.as_str() {
            "and" => {
                let mut v = vec![];
                while !self.at_close() {
                    v.push(self.effect(d, types, scope, names)?);
                }
                Effect::And(v)
            }
            "not" => {
                self.open("`(` starting the deleted atom")?;
                let (p, ppos) = self.name("a predicate name")?;
                Effect::Del(self.atom_rest(p, ppos, d, scope, names)?)
            }
            "forall" => {
                let n = scope.len();
                let vars = self.quantified(types, scope)?;
                self.conditional += 1;
                let body = self.effect(d, types, scope, names);
                self.conditional -= 1;
                scope.truncate(n);
                Effect::Forall(vars, Box::new(body?))
            }
            "when" => {
                let c = self.formula(d, types, scope, names)?;
                self.conditional += 1;
                let body = self.effect(d, types, scope, names);
                self.conditional -= 1;
                Effect::When(c, Box::new(body?))
            }
            "increase" => {
                if self.conditional > 0 {
                    return Err(ParseError::Unsupported {
                        pos: hpos,
                        found: "`increase`".into(),
                        why: "a cost inside `forall` or `when`; costs are per action",
                    });
                }
                self.open("`(total-cost)`")?;
                self.keyword("total-cost")?;
                self.close("`)` after `total-cost`")?;
                let (n, npos) = self.sym("a non-negative integer cost")?;
                let Ok(n) = n.parse::<u32>() else {
                    return Err(ParseError::Unsupported {
                        pos: npos,
                        found: format!("`{n}`"),
                        why: "action costs must be non-negative integer constants",
                    });
                };
                Effect::IncreaseCost(n)
            }
            "decrease" | "assign" | "scale-up" | "scale-down" => {
                return Err(ParseError::Unsupported {
                    pos: hpos,
                    found: format!("`{head}`"),
                    why: "numeric effects other than `(increase (total-cost) N)`",
                });
            }
            _ if is_name(&head) => {
                return Ok(Effect::Add(self.atom_rest(head, hpos, d, scope, names)?));
            }
            _ => {
                self.i -= 1;
                return self.fail(WHAT);
            }
        };
        self.close("`)` closing the effect")?;
        Ok(e)
    }

    fn problem(&mut self, d: &Domain) -> Result<Problem> {
        let name = self.header("problem")?;
        let mut prob = Problem {
            name,
            domain: String::new(),
            objects: vec![],
            init: vec![],
            numeric_init: vec![],
            goal: Formula::And(vec![]),
            minimize_cost: false,
        };
        let types: HashMap<String, Pos> = d
            .types
            .iter()
            .map(|t| (t.name.clone(), self.pos()))
            .collect();
        // Constants and objects, with the index of their declaration (constants first).
        let mut objects: HashMap<String, usize> = HashMap::new();
        let mut obj_pos: Vec<Pos> = vec![];
        for c in &d.constants {
            objects.insert(c.name.clone(), obj_pos.len());
            obj_pos.push(self.pos()); // never reported: a clash with a constant has its own error
        }
        let mut goal_seen = false;
        while !self.at_close() {
            let (sec, spos) = self.section("a problem section such as `(:objects` or `(:init`")?;
            match sec.as_str() {
                ":domain" => {
                    let (n, p) = self.name("the domain's name")?;
                    if n != d.name {
                        return Err(ParseError::Unexpected {
                            pos: p,
                            found: format!("`{n}`"),
                            expected: format!("the domain's name `{}`", d.name),
                        });
                    }
                    prob.domain = n;
                }
                ":requirements" => {
                    while !self.at_close() {
                        self.sym("a requirement")?;
                    }
                }
                ":objects" => {
                    for (o, p, ty, tpos) in self.typed_names(false)? {
                        check_type(&ty, &types, &tpos)?;
                        if let Some(&first) = objects.get(&o) {
                            if first < d.constants.len() {
                                return Err(ParseError::ShadowsConstant { pos: p, name: o });
                            }
                            return Err(dup(p, "object", o, &obj_pos[first]));
                        }
                        objects.insert(o.clone(), obj_pos.len());
                        obj_pos.push(p);
                        prob.objects.push(Typed { name: o, ty });
                    }
                }
                ":init" => {
                    while !self.at_close() {
                        self.init_entry(d, &objects, &mut prob)?;
                    }
                }
                ":goal" => {
                    let mut scope = vec![];
                    let mut names = Names::Problem(&objects);
                    prob.goal = self.formula(d, &types, &mut scope, &mut names)?;
                    goal_seen = true;
                }
                ":metric" => {
                    self.keyword("minimize")?;
                    self.open("`(total-cost)`")?;
                    self.keyword("total-cost")?;
                    self.close("`)` after `total-cost`")?;
                    prob.minimize_cost = true;
                }
                _ => {
                    return Err(ParseError::Unsupported {
                        pos: spos,
                        found: format!("`{sec}`"),
                        why: "problem sections: :domain :requirements :objects :init :goal :metric",
                    });
                }
            }
            self.close("`)` closing the section")?;
        }
        if !goal_seen {
            return self.fail("a `(:goal` section");
        }
        self.close("`)` closing `define`")?;
        if prob.domain.is_empty() {
            return Err(ParseError::Truncated {
                pos: self.pos(),
                expected: "a `(:domain NAME)` section".into(),
            });
        }
        for (n, p) in &d.free_names {
            if !objects.contains_key(n) {
                return Err(ParseError::UndeclaredObject {
                    pos: p.clone(),
                    name: n.clone(),
                });
            }
        }
        Ok(prob)
    }

    /// One `(pred obj ...)` or `(= (function obj ...) N)` of `:init`.
    fn init_entry(
        &mut self,
        d: &Domain,
        objects: &HashMap<String, usize>,
        prob: &mut Problem,
    ) -> Result<()> {
        self.open("`(` starting an initial fact")?;
        let (head, hpos) = self.sym("a predicate name or `=`")?;
        if head == "=" {
            self.open("`(function ...)`")?;
            let (f, fpos) = self.name("a function name")?;
            let Some(sig) = d.functions.iter().find(|s| s.name == f) else {
                return Err(ParseError::Unexpected {
                    pos: fpos,
                    found: format!("`{f}`"),
                    expected: format!(
                        "a declared function ({})",
                        known(d.functions.iter().map(|s| s.name.as_str()))
                    ),
                });
            };
            let args = self.objects_until_close(objects)?;
            if args.len() != sig.params.len() {
                return Err(ParseError::Arity {
                    pos: fpos,
                    name: f,
                    expected: sig.params.len(),
                    found: args.len(),
                });
            }
            self.close("`)` closing the function term")?;
            let (v, vpos) = self.sym("an integer value")?;
            let Ok(v) = v.parse::<i64>() else {
                return Err(ParseError::Unsupported {
                    pos: vpos,
                    found: format!("`{v}`"),
                    why: "numeric values must be integers",
                });
            };
            self.close("`)` closing `=`")?;
            prob.numeric_init.push((Fact { predicate: f, args }, v));
            return Ok(());
        }
        if !is_name(&head) {
            self.i -= 1;
            return self.fail("a predicate name");
        }
        let Some(sig) = d.predicate(&head) else {
            return Err(ParseError::UndeclaredPredicate {
                pos: hpos,
                name: head,
                known: known(d.predicates.iter().map(|p| p.name.as_str())),
            });
        };
        let args = self.objects_until_close(objects)?;
        if args.len() != sig.params.len() {
            return Err(ParseError::Arity {
                pos: hpos,
                name: head,
                expected: sig.params.len(),
                found: args.len(),
            });
        }
        self.close("`)` closing the fact")?;
        prob.init.push(Fact {
            predicate: head,
            args,
        });
        Ok(())
    }
}

impl Parser<'_> {
    /// Declared object names up to (not including) the closing parenthesis.
    fn objects_until_close(&mut self, objects: &HashMap<String, usize>) -> Result<Vec<String>> {
        let mut args = vec![];
        while !self.at_close() {
            let (o, p) = self.name("an object name or `)`")?;
            if !objects.contains_key(&o) {
                return Err(ParseError::UndeclaredObject { pos: p, name: o });
            }
            args.push(o);
        }
        Ok(args)
    }
}

/// A plain PDDL name: not a variable, keyword, `-` or number-only punctuation.
fn is_name(s: &str) -> bool {
    !s.is_empty() && !s.starts_with('?') && !s.starts_with(':') && s != "-"
}

fn check_type(ty: &TypeRef, types: &HashMap<String, Pos>, pos: &Pos) -> Result<()> {
    for n in ty.names() {
        if n != OBJECT && !types.contains_key(n) {
            let mut names: Vec<&str> = types.keys().map(|s| s.as_str()).collect();
            names.sort_unstable();
            names.insert(0, OBJECT);
            return Err(ParseError::UndeclaredType {
                pos: pos.clone(),
                name: n.clone(),
                known: known(names.into_iter()),
            });
        }
    }
    Ok(())
}

fn dup(pos: Pos, what: &'static str, name: String, first: &Pos) -> ParseError {
    ParseError::Duplicate {
        pos,
        what,
        name,
        first: first.clone(),
    }
}
