//! The errors of the PDDL engine. Every parse error names `file:line:col`, what was found
//! and what was expected, so that a person can fix the file without reading our code.

use std::fmt;
use std::sync::Arc;

/// A place in a PDDL file, printed `file:line:col` (1-based).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pos {
    pub file: Arc<str>,
    pub line: u32,
    pub col: u32,
}

impl Pos {
    pub fn new(file: &Arc<str>, line: u32, col: u32) -> Self {
        Pos {
            file: file.clone(),
            line,
            col,
        }
    }
}

impl fmt::Display for Pos {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}:{}", self.file, self.line, self.col)
    }
}

/// Why a domain or problem file was rejected.
#[derive(Debug, thiserror::Error)]
pub enum ParseError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{pos}: unexpected end of input, expected {expected}")]
    Truncated { pos: Pos, expected: String },
    #[error("{pos}: found {found}, expected {expected}")]
    Unexpected {
        pos: Pos,
        found: String,
        expected: String,
    },
    #[error("{pos}: undeclared type `{name}`, expected one of the declared types ({known})")]
    UndeclaredType {
        pos: Pos,
        name: String,
        known: String,
    },
    #[error(
        "{pos}: undeclared predicate `{name}`, expected one of the declared predicates ({known})"
    )]
    UndeclaredPredicate {
        pos: Pos,
        name: String,
        known: String,
    },
    #[error(
        "{pos}: undeclared object `{name}`, expected a constant of the domain or an object of the problem"
    )]
    UndeclaredObject { pos: Pos, name: String },
    #[error(
        "{pos}: undeclared variable `{name}`, expected a parameter or a quantified variable in scope"
    )]
    UndeclaredVariable { pos: Pos, name: String },
    #[error("{pos}: `{name}` takes {expected} argument(s), found {found}")]
    Arity {
        pos: Pos,
        name: String,
        expected: usize,
        found: usize,
    },
    #[error("{pos}: duplicate {what} `{name}`, expected a new name (first defined at {first})")]
    Duplicate {
        pos: Pos,
        what: &'static str,
        name: String,
        first: Pos,
    },
    #[error("{pos}: object `{name}` is already a constant of the domain, expected a new name")]
    ShadowsConstant { pos: Pos, name: String },
    #[error("{pos}: found {found}, which this engine does not support ({why})")]
    Unsupported {
        pos: Pos,
        found: String,
        why: &'static str,
    },
}

/// Why a parsed domain and problem could not be grounded.
#[derive(Debug, thiserror::Error)]
pub enum GroundError {
    /// Only for ASTs not made by the parser, which checks all of this with positions.
    #[error("{what} `{name}` is not declared (in `{context}`)")]
    Undeclared {
        what: &'static str,
        name: String,
        context: String,
    },
    #[error("too many {what}: {count} (the limit is {limit})")]
    TooMany {
        what: &'static str,
        count: usize,
        limit: usize,
    },
}

/// Why a plan could not be read.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{file}:{line}: cannot read `{text}` as an action, expected `(name arg ...)`, `name(arg:type, ...)` or `name arg ...`"
    )]
    Syntax {
        file: String,
        line: usize,
        text: String,
    },
    #[error("{file}:{line}: unknown action `{name}`, expected one of the domain's actions")]
    UnknownAction {
        file: String,
        line: usize,
        name: String,
    },
    #[error("{file}:{line}: action `{name}` takes {expected} argument(s), found {found}")]
    Arity {
        file: String,
        line: usize,
        name: String,
        expected: usize,
        found: usize,
    },
    #[error("{file}:{line}: unknown object `{name}`, expected one of the problem's objects")]
    UnknownObject {
        file: String,
        line: usize,
        name: String,
    },
    #[error(
        "{file}:{line}: object `{object}` is not of type `{expected}` (parameter {index} of `{action}`)"
    )]
    WrongType {
        file: String,
        line: usize,
        action: String,
        index: usize,
        object: String,
        expected: String,
    },
}
