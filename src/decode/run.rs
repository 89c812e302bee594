//! The decoding loop on the backbone: one branch (greedy) or two branches as one batch of
//! two (contrastive), sharing the prompt's keys and values. Each step masks the branches'
//! logits with the constraint (if any), chooses a token by the rule, then appends every
//! token the constraint forces after it without a choice, and feeds the chosen and forced
//! tokens to every branch in one forward pass (rows of a prefill). The caller owns the
//! model's [`BlockHook`]: the memory module reads R+ in sequence 0 and R- in sequence 1.
//! In closed loop, where only the first actions of a plan are executed before the next
//! observation, the loop can stop after a number of complete action lines.
//! With drafts on ([`Decoder::drafting`]), each pass also feeds a guess of the next tokens
//! (`draft`) and keeps the ones the rule would have chosen; the rejected ones' positions
//! are forgotten, so the plan is the same as without drafts.
//! The loop runs on anything that implements [`Branches`]: the CPU backbone (`run`) or
//! the device path (`model::device::DeviceState`).

use std::sync::Arc;

use super::DecodeError;
use super::constraint::{Advance, Constraint};
use super::contrastive::choose;
use super::draft::Drafter;
use crate::model::device::{DeviceModel, DeviceState};
use crate::model::generate::{Stop, argmax, prefill};
use crate::model::kv_cache::KvCache;
use crate::model::llama::{BlockHook, Model, Row, Scratch};

/// The model side of the decoding loop: branches that always take the same tokens.
pub trait Branches {
    /// How many branches (1 or 2).
    fn count(&self) -> usize;
    /// The branches' next-token logits after each of the last `tail` tokens fed (one
    /// after the prompt), branch-major: `tail × vocab` each.
    fn logits(&self) -> &[f32];
    /// Positions left in the fullest branch.
    fn remaining(&self) -> usize;
    /// Runs `tokens` through every branch, with the logits after each of the last `tail`
    /// of them (at least one).
    fn feed(&mut self, tokens: &[u32], tail: usize) -> Result<(), DecodeError>;
    /// Forgets the last `n` tokens fed to every branch (draft tokens the rule rejected).
    fn rewind(&mut self, n: usize);
}

/// The CPU backbone's branches: one cache each, a batch of rows per feed.
struct CpuBranches<'a, 'c> {
    model: &'a Model,
    scratch: &'a mut Scratch,
    caches: &'a mut [&'c mut KvCache],
    hook: &'a mut dyn BlockHook,
    rows: &'a mut Vec<Row>,
}

impl Branches for CpuBranches<'_, '_> {
    fn count(&self) -> usize {
        self.caches.len()
    }

    fn logits(&self) -> &[f32] {
        self.scratch.logits()
    }

    fn remaining(&self) -> usize {
        self.caches.iter().map(|c| c.remaining()).min().unwrap_or(0)
    }

    /// Rows of every branch, in chunks of the scratch's rows (the last one full, so that
    /// it holds the `tail`), logits after the last chunk.
    fn feed(&mut self, tokens: &[u32], tail: usize) -> Result<(), DecodeError> {
        let n = self.caches.len();
        let per = (self.scratch.max_rows() / n).max(1);
        let (before, last) = tokens.split_at(tokens.len().saturating_sub(per));
        let parts = before.chunks(per).map(|p| (p, 0));
        for (part, tail) in parts.chain([(last, tail)]) {
            self.rows.clear();
            for seq in 0..n {
                self.rows
                    .extend(part.iter().map(|&token| Row { seq, token }));
            }
            self.model
                .forward_tail(self.scratch, self.rows, self.caches, self.hook, tail)?;
        }
        Ok(())
    }

    fn rewind(&mut self, n: usize) {
        for c in self.caches.iter_mut() {
            c.truncate(c.len().saturating_sub(n));
        }
    }
}

/// The device path's branches: the sequences of a [`DeviceState`].
pub struct DeviceBranches<'a> {
    pub model: &'a DeviceModel,
    pub state: &'a mut DeviceState,
}

impl Branches for DeviceBranches<'_> {
    fn count(&self) -> usize {
        self.state.batch()
    }

    fn logits(&self) -> &[f32] {
        self.state.logits()
    }

    fn remaining(&self) -> usize {
        self.state.remaining()
    }

    fn feed(&mut self, tokens: &[u32], tail: usize) -> Result<(), DecodeError> {
        Ok(self.state.forward_tail(self.model, tokens, tail)?)
    }

    fn rewind(&mut self, n: usize) {
        let len = self.state.len();
        self.state.truncate(len.saturating_sub(n));
    }
}

/// How a token is chosen from the branches' (masked) logits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rule {
    /// argmax of the single branch.
    Greedy,
    /// argmax of p_CP (Eq. 13) of branch 0 (p+) against branch 1 (p-).
    Contrastive { theta: f32 },
}

impl Rule {
    pub fn branches(self) -> usize {
        match self {
            Rule::Greedy => 1,
            Rule::Contrastive { .. } => 2,
        }
    }
}

/// Why decoding ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum End {
    /// At this end token (not part of the plan).
    Token(u32),
    /// The token budget was spent.
    MaxTokens,
    /// A branch's cache had no room for the next tokens.
    CacheFull,
    /// The action budget was reached (see [`Decoder::stop_after_actions`]).
    Actions,
}

/// A decoded plan and what it cost.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Decoded {
    /// The plan's tokens; the end token is not among them.
    pub tokens: Vec<u32>,
    pub stop: End,
    /// Tokens chosen by the rule.
    pub chosen: usize,
    /// Tokens the constraint forced (appended without a choice).
    pub forced: usize,
    /// Chosen tokens that a draft had guessed (checked in the pass that fed the token
    /// before them).
    pub drafted: usize,
    /// Forward passes of the batch.
    pub forwards: usize,
}

/// What taking a token does to the plan.
enum Take {
    /// The plan goes on with the token.
    Push,
    /// The plan ends with the token (the action budget).
    PushAndEnd(End),
    /// The plan ends before the token (an end token).
    End(End),
}

/// The loop's rule and buffers, sized once for a vocabulary and a plan length.
pub struct Decoder {
    rule: Rule,
    vocab: usize,
    plus: Vec<f32>,
    minus: Vec<f32>,
    pending: Vec<u32>,
    rows: Vec<Row>,
    /// Per token id: whether it ends an action line; and how many lines end the plan.
    actions: Option<(Box<[bool]>, usize)>,
    drafter: Option<Drafter>,
    /// The draft of a step, and the tokens fed (chosen, forced, draft).
    draft: Vec<u32>,
    feed: Vec<u32>,
}

impl Decoder {
    /// Decoding by `rule`, with buffers for logits rows of `vocab` and plans of up to
    /// `max_tokens` tokens.
    pub fn new(rule: Rule, vocab: usize, max_tokens: usize) -> Self {
        Self {
            rule,
            vocab,
            plus: vec![0.0; vocab],
            minus: vec![0.0; vocab],
            pending: Vec::with_capacity(max_tokens + 1),
            rows: Vec::with_capacity(2 * (max_tokens + 1)),
            actions: None,
            drafter: None,
            draft: Vec::new(),
            feed: Vec::with_capacity(max_tokens + 1),
        }
    }

    /// Feeds each step a draft of up to `max_draft` tokens (0: none) looked up in the plan
    /// and the newest `max_prompt` tokens of its prompt (`decode::draft`); plans stay the
    /// same, passes get fewer.
    pub fn drafting(&mut self, max_draft: usize, max_prompt: usize) {
        let max_plan = self.pending.capacity();
        self.drafter = (max_draft > 0).then(|| Drafter::new(max_draft, max_prompt, max_plan));
        self.draft = Vec::with_capacity(max_draft);
        self.feed = Vec::with_capacity(max_plan + max_draft);
    }

    /// Ends every plan after `max` complete action lines (closed loop). `ends_line[t]`
    /// says whether token `t` ends a line (its text holds a newline).
    pub fn stop_after_actions(&mut self, ends_line: Box<[bool]>, max: usize) {
        self.actions = Some((ends_line, max));
    }

    pub fn rule(&self) -> Rule {
        self.rule
    }

    /// One choice: masks the branches' rows of `logits` (branch-major, `vocab` each) with
    /// `constraint`, then applies the rule. Does not advance the constraint.
    pub fn choose(
        &mut self,
        logits: &[f32],
        constraint: Option<&mut Constraint>,
    ) -> Result<u32, DecodeError> {
        self.choose_at(logits, 1, 0, constraint)
    }

    /// [`Decoder::choose`] from row `at` of each branch's `tail` rows.
    fn choose_at(
        &mut self,
        logits: &[f32],
        tail: usize,
        at: usize,
        constraint: Option<&mut Constraint>,
    ) -> Result<u32, DecodeError> {
        let (rule, v) = (self.rule, self.vocab);
        let n = rule.branches();
        if logits.len() != n * tail * v || at >= tail {
            return Err(DecodeError::Branches {
                rule,
                need: n,
                got: logits.len() / (tail * v).max(1),
            });
        }
        let row = |seq: usize| &logits[(seq * tail + at) * v..(seq * tail + at + 1) * v];
        self.plus.copy_from_slice(row(0));
        if n == 2 {
            self.minus.copy_from_slice(row(1));
        }
        if let Some(c) = constraint {
            c.mask(&mut self.plus);
            if n == 2 {
                c.mask(&mut self.minus);
            }
        }
        match rule {
            Rule::Greedy => argmax(&self.plus).ok_or(DecodeError::NaN),
            Rule::Contrastive { theta } => Ok(choose(&self.plus, &self.minus, theta)?),
        }
    }

    /// Decodes a plan on the CPU backbone. `caches` are the branches (one per
    /// `Rule::branches`), each already holding the prompt, and `scratch.logits()` holds
    /// their next-token logits (see [`share_prompt`]). As [`Decoder::run_on`].
    #[allow(clippy::too_many_arguments)] // the CPU backbone's parts, borrowed apart
    pub fn run(
        &mut self,
        model: &Model,
        scratch: &mut Scratch,
        caches: &mut [&mut KvCache],
        hook: &mut dyn BlockHook,
        constraint: Option<&mut Constraint>,
        stop: &Stop,
        prompt: &[&[u32]],
    ) -> Result<Decoded, DecodeError> {
        let mut rows = std::mem::take(&mut self.rows);
        let mut b = CpuBranches {
            model,
            scratch,
            caches,
            hook,
            rows: &mut rows,
        };
        let out = self.run_on(&mut b, constraint, stop, prompt);
        self.rows = rows;
        out
    }

    /// Decodes a plan on `branches` (one per `Rule::branches`), whose logits are those
    /// after the prompt (`prompt`, in parts: where drafts are looked up). Stops at a token
    /// of `stop.tokens`, at the constraint's end token, after `stop.max_tokens` tokens,
    /// when a branch is full, or at the action budget.
    pub fn run_on(
        &mut self,
        branches: &mut dyn Branches,
        mut constraint: Option<&mut Constraint>,
        stop: &Stop,
        prompt: &[&[u32]],
    ) -> Result<Decoded, DecodeError> {
        let rule = self.rule;
        let n = rule.branches();
        if branches.count() != n {
            return Err(DecodeError::Branches {
                rule,
                need: n,
                got: branches.count(),
            });
        }
        let mut d = Decoded {
            tokens: Vec::with_capacity(stop.max_tokens),
            stop: End::MaxTokens,
            chosen: 0,
            forced: 0,
            drafted: 0,
            forwards: 0,
        };
        if let Some(dr) = self.drafter.as_mut() {
            dr.begin(prompt);
        }
        let mut lines = 0;
        // The logits rows per branch of the last pass, the row the next choice reads, and
        // that choice when the check of a draft already made it.
        let (mut tail, mut at, mut ahead) = (1, 0, None);
        while d.tokens.len() < stop.max_tokens {
            let t = match ahead.take() {
                Some(t) => t,
                None => self.choose_at(branches.logits(), tail, at, constraint.as_deref_mut())?,
            };
            d.chosen += 1;
            self.pending.clear();
            let (mut t, mut forced, mut ended) = (t, false, None);
            loop {
                match self.take(t, constraint.as_deref_mut(), stop, &mut lines)? {
                    Take::End(end) => {
                        ended = Some(end);
                        break;
                    }
                    Take::PushAndEnd(end) => ended = Some(end),
                    Take::Push => {}
                }
                self.pending.push(t);
                d.forced += usize::from(forced);
                if ended.is_some() || d.tokens.len() + self.pending.len() == stop.max_tokens {
                    break;
                }
                match constraint.as_deref().and_then(Constraint::forced) {
                    Some(f) => (t, forced) = (f, true),
                    None => break,
                }
            }
            d.tokens.extend_from_slice(&self.pending);
            if let Some(end) = ended {
                d.stop = end;
                return Ok(d);
            }
            if d.tokens.len() == stop.max_tokens {
                break;
            }
            if branches.remaining() < self.pending.len() {
                d.stop = End::CacheFull;
                return Ok(d);
            }
            self.draft.clear();
            if let Some(dr) = self.drafter.as_mut() {
                dr.push(&self.pending);
                let room = (stop.max_tokens - d.tokens.len())
                    .min(branches.remaining() - self.pending.len());
                dr.draft(room, &mut self.draft);
            }
            self.feed.clear();
            self.feed.extend_from_slice(&self.pending);
            self.feed.extend_from_slice(&self.draft);
            tail = self.draft.len() + 1;
            branches.feed(&self.feed, tail)?;
            d.forwards += 1;
            // The draft's tokens as long as the rule agrees: the logits after the token
            // before each say what it would have chosen.
            at = 0;
            let mut ended = None;
            while ended.is_none() && at < self.draft.len() {
                let guess = self.draft[at];
                let t = self.choose_at(branches.logits(), tail, at, constraint.as_deref_mut())?;
                if t != guess {
                    ahead = Some(t);
                    break;
                }
                d.chosen += 1;
                d.drafted += 1;
                at += 1;
                ended = match self.take(t, constraint.as_deref_mut(), stop, &mut lines)? {
                    Take::End(end) => Some(end),
                    Take::PushAndEnd(end) => {
                        d.tokens.push(t);
                        Some(end)
                    }
                    Take::Push => {
                        d.tokens.push(t);
                        None
                    }
                };
            }
            // The caches keep the accepted tokens only (an end token is not kept).
            let kept = at - usize::from(matches!(ended, Some(End::Token(_))));
            branches.rewind(self.draft.len() - kept);
            if let Some(end) = ended {
                d.stop = end;
                return Ok(d);
            }
            if let Some(dr) = self.drafter.as_mut() {
                dr.push(&self.draft[..at]);
            }
        }
        Ok(d)
    }

    /// What token `t` does to the plan: an end token or the constraint's end ends it
    /// before `t`; the last line of the action budget ends it with `t`. Advances the
    /// constraint and counts `lines`.
    fn take(
        &self,
        t: u32,
        constraint: Option<&mut Constraint>,
        stop: &Stop,
        lines: &mut usize,
    ) -> Result<Take, DecodeError> {
        if stop.tokens.contains(&t) {
            return Ok(Take::End(End::Token(t)));
        }
        if let Some(c) = constraint
            && c.advance(t)? == Advance::End
        {
            return Ok(Take::End(End::Token(t)));
        }
        if let Some((ends_line, max)) = &self.actions
            && ends_line.get(t as usize) == Some(&true)
        {
            *lines += 1;
            if *lines >= *max {
                return Ok(Take::PushAndEnd(End::Actions));
            }
        }
        Ok(Take::Push)
    }
}

/// Prefills `prompt` once and returns `branches` caches (room for `capacity` tokens each
/// after the prompt) that share its keys and values; `scratch.logits()` then holds each
/// branch's next-token logits. The prompt's last token runs once per branch, as one batch,
/// so that a block hook can tell the branches apart from the first logits on.
pub fn share_prompt(
    model: &Model,
    scratch: &mut Scratch,
    prompt: &[u32],
    branches: usize,
    capacity: usize,
    hook: &mut dyn BlockHook,
) -> Result<Vec<KvCache>, DecodeError> {
    let (&last, body) = prompt
        .split_last()
        .ok_or_else(|| crate::model::llama::ModelError::Batch("empty prompt".into()))?;
    let mut first = KvCache::new(model.config(), body.len().max(1));
    if !body.is_empty() {
        prefill(model, scratch, &mut first, body, hook)?;
    }
    let shared = first.freeze();
    let mut caches: Vec<KvCache> = (0..branches)
        .map(|_| KvCache::with_prefix(model.config(), Arc::clone(&shared), capacity + 1))
        .collect();
    let rows: Vec<Row> = (0..branches).map(|seq| Row { seq, token: last }).collect();
    let mut refs: Vec<&mut KvCache> = caches.iter_mut().collect();
    model.forward(scratch, &rows, &mut refs, hook, true)?;
    Ok(caches)
}
