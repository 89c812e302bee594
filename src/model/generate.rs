//! Greedy generation on one sequence: prefill the prompt in chunks, then one token per
//! forward pass, with a hook on every step's logits (constrained and contrastive decoding
//! mask or rescore them there) and explicit stop conditions.

use std::time::{Duration, Instant};

use super::kv_cache::KvCache;
use super::llama::{BlockHook, Model, ModelError, Row, Scratch};
use super::tokenizer::{Tokenizer, TokenizerError};

/// When generation ends.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Stop {
    /// At most this many new tokens.
    pub max_tokens: usize,
    /// Any of these tokens ends generation; it is not part of the output.
    pub tokens: Vec<u32>,
}

/// Why generation ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    Token(u32),
    MaxTokens,
    /// The KV cache has no room for another position.
    CacheFull,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Generation {
    pub tokens: Vec<u32>,
    pub stop: StopReason,
}

/// Appends `tokens` to `cache` in chunks of `scratch.max_rows()`, computing logits only
/// after the last one (left in `scratch.logits()`).
pub fn prefill(
    model: &Model,
    scratch: &mut Scratch,
    cache: &mut KvCache,
    tokens: &[u32],
    hook: &mut dyn BlockHook,
) -> Result<(), ModelError> {
    if tokens.len() > cache.remaining() {
        return Err(ModelError::CacheFull {
            seq: 0,
            need: tokens.len(),
            left: cache.remaining(),
        });
    }
    let chunk = scratch.max_rows();
    let mut rows = Vec::with_capacity(chunk);
    let n = tokens.len().div_ceil(chunk);
    for (i, part) in tokens.chunks(chunk).enumerate() {
        rows.clear();
        rows.extend(part.iter().map(|&token| Row { seq: 0, token }));
        model.forward(scratch, &rows, &mut [&mut *cache], hook, i + 1 == n)?;
    }
    Ok(())
}

/// Index of the largest value (the first of equals); `None` for an empty or all-NaN slice.
pub fn argmax(xs: &[f32]) -> Option<u32> {
    let mut best: Option<(usize, f32)> = None;
    for (i, &x) in xs.iter().enumerate() {
        if best.is_none_or(|(_, b)| x > b) {
            best = Some((i, x));
        }
    }
    best.map(|(i, _)| i as u32)
}

/// Greedy decoding of `prompt` (appended to `cache`, which may hold a prefix already).
/// Before each choice `logits_hook(generated_so_far, logits)` may change the logits.
pub fn generate(
    model: &Model,
    scratch: &mut Scratch,
    cache: &mut KvCache,
    prompt: &[u32],
    stop: &Stop,
    block_hook: &mut dyn BlockHook,
    logits_hook: &mut dyn FnMut(&[u32], &mut [f32]),
) -> Result<Generation, ModelError> {
    if prompt.is_empty() {
        return Err(ModelError::Batch("empty prompt".into()));
    }
    prefill(model, scratch, cache, prompt, block_hook)?;
    let mut out = Vec::with_capacity(stop.max_tokens);
    if stop.max_tokens == 0 {
        return Ok(Generation {
            tokens: out,
            stop: StopReason::MaxTokens,
        });
    }
    let mut logits = scratch.logits().to_vec();
    loop {
        logits_hook(&out, &mut logits);
        let next = argmax(&logits).ok_or_else(|| ModelError::Batch("logits are all NaN".into()))?;
        if stop.tokens.contains(&next) {
            return Ok(Generation {
                tokens: out,
                stop: StopReason::Token(next),
            });
        }
        out.push(next);
        if out.len() == stop.max_tokens {
            return Ok(Generation {
                tokens: out,
                stop: StopReason::MaxTokens,
            });
        }
        if cache.remaining() == 0 {
            return Ok(Generation {
                tokens: out,
                stop: StopReason::CacheFull,
            });
        }
        let row = [Row {
            seq: 0,
            token: next,
        }];
        model.forward(scratch, &row, &mut [&mut *cache], block_hook, true)?;
        logits.copy_from_slice(scratch.logits());
    }
}

/// Why [`complete`] failed.
#[derive(Debug, thiserror::Error)]
pub enum CompleteError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Tokenizer(#[from] TokenizerError),
}

/// A timed completion of a text prompt by the backbone alone (`nesypr generate`): what the
/// model says without the memory path, and how fast.
#[derive(Debug, Clone)]
pub struct Completion {
    pub text: String,
    pub prompt_tokens: usize,
    pub generation: Generation,
    pub prefill: Duration,
    pub decode: Duration,
}

/// Greedy completion of `text` (special tokens recognized) up to `max_tokens` new tokens or
/// a control token, in a cache sized for exactly that.
pub fn complete(
    model: &Model,
    tokenizer: &Tokenizer,
    text: &str,
    max_tokens: usize,
) -> Result<Completion, CompleteError> {
    let ids = tokenizer.encode(text)?;
    let mut cache = KvCache::new(model.config(), ids.len() + max_tokens);
    let mut scratch = model.scratch(128, 1);
    let stop = Stop {
        max_tokens,
        tokens: tokenizer.control_tokens().to_vec(),
    };
    let (generation, prefill, decode) =
        timed_generate(model, &mut scratch, &mut cache, &ids, &stop)?;
    Ok(Completion {
        text: tokenizer.decode(&generation.tokens)?,
        prompt_tokens: ids.len(),
        generation,
        prefill,
        decode,
    })
}

/// [`generate`] with no hooks, timed: the prefill (until the first choice) and the decode
/// (from there to the end), measured inside the one call.
pub fn timed_generate(
    model: &Model,
    scratch: &mut Scratch,
    cache: &mut KvCache,
    prompt: &[u32],
    stop: &Stop,
) -> Result<(Generation, Duration, Duration), ModelError> {
    let start = Instant::now();
    let mut prefilled = None;
    let generation = generate(model, scratch, cache, prompt, stop, &mut (), &mut |_, _| {
        prefilled.get_or_insert_with(Instant::now);
    })?;
    let end = Instant::now();
    let prefilled = prefilled.unwrap_or(end);
    Ok((generation, prefilled - start, end - prefilled))
}
