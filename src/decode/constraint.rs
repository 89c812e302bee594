//! Decoding constraints (DESIGN.md D5) as a token-level automaton over a task's action
//! lines. A line is `name arg ... arg\n` (the compact plan syntax of `prompt/`), the plan
//! ends with the end token `<|im_end|>`. The automaton is a trie of the token sequences of
//! every *well-formed* line: each action schema of the domain with every type-correct
//! choice of the task's objects (`Schema::params`, before reachability pruning, so that a
//! line grounding dropped as never applicable is still well-formed). At the root, the end
//! token is also allowed.
//!
//! - `grammar`: any path of the trie: every line is a well-formed grounded action.
//! - `applicable`: only lines whose operator is applicable in the state reached so far;
//!   the state advances after each complete line. Lines are numbered in the trie's
//!   depth-first order, so each node's lines are a contiguous range and "some line below
//!   this node is applicable" is one subtraction in a prefix count, recomputed once per
//!   line (not per token).
//!
//! Every buffer is sized when the [`Constraint`] is made: masking and advancing allocate
//! nothing.

use std::str::FromStr;

use crate::model::tokenizer::{Tokenizer, TokenizerError};
use crate::pddl::{GroundTask, State};

/// Which plans decoding may produce.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Mode {
    /// Any token (the paper's setting).
    #[default]
    None,
    /// Only well-formed grounded actions of the task's objects.
    Grammar,
    /// Only actions applicable in the state reached so far.
    Applicable,
}

impl FromStr for Mode {
    type Err = ConstraintError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "none" => Ok(Mode::None),
            "grammar" => Ok(Mode::Grammar),
            "applicable" => Ok(Mode::Applicable),
            _ => Err(ConstraintError::Mode(s.to_owned())),
        }
    }
}

/// At most this many well-formed lines per task (a trie of ~10 tokens a line).
pub const MAX_LINES: usize = 1 << 21;

/// Lines of a task whose tokens are checked against the encoding of the whole line when
/// the automaton is built (all of them for smaller tasks, an even sample for larger).
pub const CHECKED: usize = 20_000;

#[derive(Debug, thiserror::Error)]
pub enum ConstraintError {
    #[error("constraint mode '{0}' is unknown (none, grammar or applicable)")]
    Mode(String),
    #[error(
        "task {task}: {lines} well-formed action lines or more, above the limit of {max}; \
         use --constrain none"
    )]
    TooManyLines {
        task: String,
        lines: usize,
        max: usize,
    },
    #[error(transparent)]
    Tokenizer(#[from] TokenizerError),
    #[error(
        "task {task}: the tokens of '{line}' are not the concatenation of its words' \
         tokens, so the automaton cannot follow this tokenizer"
    )]
    Tokenization { task: String, line: String },
    #[error("task {task}: the line '{line}' is a prefix of another line or written twice")]
    Prefix { task: String, line: String },
    #[error("token {token} is not allowed here (allowed: {allowed:?})")]
    NotAllowed { token: u32, allowed: Vec<u32> },
}

/// What a token did to the automaton.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Advance {
    /// Inside a line.
    Token,
    /// Completed line `line` (see [`Automaton::line_operator`]).
    Line(u32),
    /// The end token: the plan is complete.
    End,
}

const NO_LINE: u32 = u32::MAX;

/// The trie of a task's well-formed action lines, built once per task.
pub struct Automaton {
    end: u32,
    /// Node n's children are `tok[first[n]..first[n + 1]]` → `child[..]`, tokens increasing.
    first: Vec<u32>,
    tok: Vec<u32>,
    child: Vec<u32>,
    /// The line a node completes, or `NO_LINE`.
    line: Vec<u32>,
    /// The lines through node n are `lo[n]..hi[n]`.
    lo: Vec<u32>,
    hi: Vec<u32>,
    /// Each line's operator in `GroundTask::operators`, if grounding kept it.
    op: Vec<Option<u32>>,
    max_degree: usize,
}

impl Automaton {
    /// The automaton of `task`'s lines under `tok`; `end` is the plan's end token.
    pub fn new(task: &GroundTask, tok: &Tokenizer, end: u32) -> Result<Self, ConstraintError> {
        let name = task.problem_name.clone();
        // Token pieces: a schema name opens a line, each argument is " obj", "\n" closes.
        // The pre-tokenizer splits at a space before a word and at a newline, so a line's
        // tokens are its pieces' tokens (checked below, see `CHECKED`).
        let newline = tok.encode("\n")?;
        let objects = task
            .objects
            .iter()
            .map(|o| tok.encode(&format!(" {}", o.to_lowercase())))
            .collect::<Result<Vec<_>, _>>()?;
        let total: usize = task
            .schemas
            .iter()
            .map(|s| s.params.iter().map(|p| p.1.len()).product::<usize>())
            .fold(0usize, usize::saturating_add);
        if total > MAX_LINES {
            return Err(ConstraintError::TooManyLines {
                task: name,
                lines: total,
                max: MAX_LINES,
            });
        }
        let mut lines: Vec<(Vec<u32>, Option<u32>)> = Vec::with_capacity(total);
        let mut args: Vec<u32> = vec![];
        let mut text = String::new();
        // Lines whose tokens are checked against the tokenizer's encoding of the whole line:
        // every line up to CHECKED lines, an even sample beyond.
        let stride = total.div_ceil(CHECKED).max(1);
        for (si, s) in task.schemas.iter().enumerate() {
            let head = tok.encode(&s.name.to_lowercase())?;
            let doms: Vec<&[u32]> = s.params.iter().map(|p| &p.1[..]).collect();
            if doms.iter().any(|d| d.is_empty()) {
                continue;
            }
            // Odometer over the parameters' object lists.
            let mut idx = vec![0usize; doms.len()];
            loop {
                args.clear();
                args.extend(idx.iter().zip(&doms).map(|(&i, d)| d[i]));
                let mut seq = head.clone();
                for &a in &args {
                    seq.extend_from_slice(&objects[a as usize]);
                }
                seq.extend_from_slice(&newline);
                if lines.len().is_multiple_of(stride) {
                    text.clear();
                    text.push_str(&s.name.to_lowercase());
                    for &a in &args {
                        text.push(' ');
                        text.push_str(&task.objects[a as usize].to_lowercase());
                    }
                    text.push('\n');
                    if tok.encode(&text)? != seq {
                        return Err(ConstraintError::Tokenization {
                            task: name,
                            line: text.trim_end().to_owned(),
                        });
                    }
                }
                let op = task.operator(si as u32, &args).map(|o| o as u32);
                lines.push((seq, op));
                let mut k = doms.len();
                let done = loop {
                    if k == 0 {
                        break true;
                    }
                    k -= 1;
                    idx[k] += 1;
                    if idx[k] < doms[k].len() {
                        break false;
                    }
                    idx[k] = 0;
                };
                if done {
                    break;
                }
            }
        }
        lines.sort_unstable_by(|a, b| a.0.cmp(&b.0));
        Self::from_sorted(name, end, &lines, tok)
    }

    /// Builds the trie from lines sorted by their token sequences.
    fn from_sorted(
        task: String,
        end: u32,
        lines: &[(Vec<u32>, Option<u32>)],
        tok: &Tokenizer,
    ) -> Result<Self, ConstraintError> {
        let prefix_err = |seq: &[u32]| ConstraintError::Prefix {
            task: task.clone(),
            line: tok.decode(seq).unwrap_or_default().trim_end().to_owned(),
        };
        // Nodes in creation (= depth-first) order; edges (parent, token, child).
        let mut line = vec![NO_LINE];
        let (mut lo, mut hi) = (vec![0u32], vec![lines.len() as u32]);
        let mut edges: Vec<(u32, u32, u32)> = vec![];
        let mut path: Vec<u32> = vec![0]; // nodes of the previous line's tokens
        let mut prev: &[u32] = &[];
        for (i, (seq, _)) in lines.iter().enumerate() {
            let i = i as u32;
            let common = seq.iter().zip(prev).take_while(|(a, b)| a == b).count();
            if i > 0 && (common == seq.len() || common == prev.len()) {
                return Err(prefix_err(seq));
            }
            path.truncate(common + 1);
            for &n in &path[1..] {
                hi[n as usize] = i + 1;
            }
            for &t in &seq[common..] {
                let n = line.len() as u32;
                let parent = *path.last().unwrap_or(&0);
                edges.push((parent, t, n));
                line.push(NO_LINE);
                lo.push(i);
                hi.push(i + 1);
                path.push(n);
            }
            line[*path.last().unwrap_or(&0) as usize] = i;
            prev = seq;
        }
        // CSR by parent (stable: tokens stay increasing, since lines are sorted).
        let n = line.len();
        let mut first = vec![0u32; n + 1];
        for &(p, _, _) in &edges {
            first[p as usize + 1] += 1;
        }
        let max_degree = first.iter().copied().max().unwrap_or(0) as usize;
        for k in 0..n {
            first[k + 1] += first[k];
        }
        let mut at: Vec<u32> = first[..n].to_vec();
        let (mut tokv, mut child) = (vec![0u32; edges.len()], vec![0u32; edges.len()]);
        for &(p, t, c) in &edges {
            let k = at[p as usize] as usize;
            tokv[k] = t;
            child[k] = c;
            at[p as usize] += 1;
        }
        Ok(Self {
            end,
            first,
            tok: tokv,
            child,
            line,
            lo,
            hi,
            op: lines.iter().map(|l| l.1).collect(),
            max_degree,
        })
    }

    /// Well-formed lines of the task.
    pub fn lines(&self) -> usize {
        self.op.len()
    }

    /// Nodes of the trie (its size).
    pub fn nodes(&self) -> usize {
        self.line.len()
    }

    /// The operator line `line` names, if grounding kept it (it did not if it can never
    /// be applicable).
    pub fn line_operator(&self, line: u32) -> Option<usize> {
        self.op
            .get(line as usize)
            .copied()
            .flatten()
            .map(|o| o as usize)
    }

    /// The end token.
    pub fn end(&self) -> u32 {
        self.end
    }

    fn children(&self, n: u32) -> std::ops::Range<usize> {
        self.first[n as usize] as usize..self.first[n as usize + 1] as usize
    }
}

/// One plan's walk through an [`Automaton`] in a mode other than `none`.
pub struct Constraint<'a> {
    a: &'a Automaton,
    task: &'a GroundTask,
    applicable_only: bool,
    node: u32,
    /// Tokens allowed now (end token included at the root).
    allowed: Vec<u32>,
    /// Their logits while a row is masked.
    saved: Vec<f32>,
    /// `count[i]`: applicable lines among `0..i` (applicable mode).
    count: Vec<u32>,
    state: State,
    next: State,
}

impl<'a> Constraint<'a> {
    /// A walk from the task's initial state; `mode` must be `grammar` or `applicable`
    /// (`none` needs no constraint).
    pub fn new(a: &'a Automaton, task: &'a GroundTask, mode: Mode) -> Self {
        let mut c = Self {
            a,
            task,
            applicable_only: mode == Mode::Applicable,
            node: 0,
            allowed: Vec::with_capacity(a.max_degree + 1),
            saved: Vec::with_capacity(a.max_degree + 1),
            count: vec![0; a.lines() + 1],
            state: task.init.clone(),
            next: task.init.clone(),
        };
        c.reset();
        c
    }

    /// Back to the start of a plan, in the initial state.
    pub fn reset(&mut self) {
        self.state.copy_from(&self.task.init);
        self.node = 0;
        self.recount();
        self.fill_allowed();
    }

    /// The tokens allowed next, increasing except that the end token comes last.
    pub fn allowed(&self) -> &[u32] {
        &self.allowed
    }

    /// The only allowed token, if exactly one is: it is appended without a choice.
    pub fn forced(&self) -> Option<u32> {
        match self.allowed[..] {
            [t] => Some(t),
            _ => None,
        }
    }

    /// The state reached by the lines so far (applicable mode; the initial state in
    /// grammar mode).
    pub fn state(&self) -> &State {
        &self.state
    }

    /// Sets every logit of `row` to −∞ except the allowed tokens' (ids past the row's end
    /// are not in the vocabulary and stay masked).
    pub fn mask(&mut self, row: &mut [f32]) {
        self.saved.clear();
        self.saved.extend(
            self.allowed
                .iter()
                .map(|&t| row.get(t as usize).copied().unwrap_or(f32::NEG_INFINITY)),
        );
        row.fill(f32::NEG_INFINITY);
        for (&t, &v) in self.allowed.iter().zip(&self.saved) {
            if let Some(x) = row.get_mut(t as usize) {
                *x = v;
            }
        }
    }

    /// Follows `token`, which must be allowed.
    pub fn advance(&mut self, token: u32) -> Result<Advance, ConstraintError> {
        if !self.allowed.contains(&token) {
            return Err(ConstraintError::NotAllowed {
                token,
                allowed: self.allowed.clone(),
            });
        }
        if self.node == 0 && token == self.a.end {
            self.allowed.clear();
            return Ok(Advance::End);
        }
        let r = self.a.children(self.node);
        let k = self.a.tok[r.clone()].binary_search(&token).map_err(|_| {
            ConstraintError::NotAllowed {
                token,
                allowed: self.allowed.clone(),
            }
        })?;
        self.node = self.a.child[r.start + k];
        let line = self.a.line[self.node as usize];
        if line == NO_LINE {
            self.fill_allowed();
            return Ok(Advance::Token);
        }
        if self.applicable_only
            && let Some(op) = self.a.line_operator(line)
        {
            self.task.operators[op].apply_into(&self.state, &mut self.next);
            std::mem::swap(&mut self.state, &mut self.next);
            self.recount();
        }
        self.node = 0;
        self.fill_allowed();
        Ok(Advance::Line(line))
    }

    fn recount(&mut self) {
        if !self.applicable_only {
            return;
        }
        let mut n = 0;
        for (i, op) in self.a.op.iter().enumerate() {
            if op.is_some_and(|o| self.task.operators[o as usize].applicable(&self.state)) {
                n += 1;
            }
            self.count[i + 1] = n;
        }
    }

    fn open(&self, node: u32) -> bool {
        !self.applicable_only
            || self.count[self.a.hi[node as usize] as usize]
                > self.count[self.a.lo[node as usize] as usize]
    }

    fn fill_allowed(&mut self) {
        self.allowed.clear();
        for k in self.a.children(self.node) {
            if self.open(self.a.child[k]) {
                self.allowed.push(self.a.tok[k]);
            }
        }
        if self.node == 0 {
            self.allowed.push(self.a.end);
        }
    }
}
