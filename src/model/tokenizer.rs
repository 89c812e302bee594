//! The tokenizer of a GGUF model, rebuilt from the file's own vocabulary and merges with
//! the `tokenizers` crate, so that no `tokenizer.json` (and no hub) is needed.
//!
//! GPT-2 style byte-level BPE (`tokenizer.ggml.model = "gpt2"`): the pre-tokenizer is
//! byte-level with the GPT-2 split regex and no prefix space, the decoder byte-level, and
//! every control token (token_type 3) is an added special token, matched whole in the
//! input. candle's `TokenizerFromGguf` adds a prefix space, which is wrong for SmolLM2
//! (`pre = "smollm"`); with this build the ids equal llama.cpp's (see tests/model_parity.rs).

use ahash::AHashMap;
use candle_core::quantized::gguf_file::Value;
use tokenizers::decoders::byte_level::ByteLevel as ByteLevelDecoder;
use tokenizers::models::bpe::BPE;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::pre_tokenizers::digits::Digits;
use tokenizers::pre_tokenizers::sequence::Sequence;
use tokenizers::{AddedToken, PreTokenizerWrapper};

use super::gguf::{GgufError, GgufFile};

#[derive(Debug, thiserror::Error)]
pub enum TokenizerError {
    #[error(transparent)]
    Gguf(#[from] GgufError),
    #[error("{path}: tokenizer model '{model}' is not supported (gpt2 byte-level BPE is)")]
    Model { path: String, model: String },
    #[error("{path}: malformed tokenizer metadata: {reason}")]
    Metadata { path: String, reason: String },
    #[error("tokenizer: {0}")]
    Tokenizers(String),
}

/// A GGUF's tokenizer, with its special token ids.
pub struct Tokenizer {
    inner: tokenizers::Tokenizer,
    bos: Option<u32>,
    eos: Option<u32>,
    /// Ids of every control token (`<|im_end|>`, `<|endoftext|>`, ...).
    control: Vec<u32>,
}

impl Tokenizer {
    pub fn from_gguf(g: &GgufFile) -> Result<Self, TokenizerError> {
        let path = g.path().display().to_string();
        let model = g.string("tokenizer.ggml.model")?;
        if model != "gpt2" {
            return Err(TokenizerError::Model {
                path,
                model: model.to_owned(),
            });
        }
        let bad = |reason: &str| TokenizerError::Metadata {
            path: path.clone(),
            reason: reason.to_owned(),
        };
        let tokens = strings(g.array("tokenizer.ggml.tokens")?)
            .ok_or_else(|| bad("tokens are not strings"))?;
        let merges = strings(g.array("tokenizer.ggml.merges")?)
            .ok_or_else(|| bad("merges are not strings"))?;
        let types: Vec<i64> = match g.array("tokenizer.ggml.token_type") {
            Ok(v) => v
                .iter()
                .map(int)
                .collect::<Option<_>>()
                .ok_or_else(|| bad("token types are not integers"))?,
            Err(_) => vec![1; tokens.len()],
        };
        let vocab: AHashMap<String, u32> = tokens
            .iter()
            .enumerate()
            .map(|(i, t)| (t.to_string(), i as u32))
            .collect();
        let merges = merges
            .iter()
            .map(|m| {
                m.split_once(' ')
                    .map(|(a, b)| (a.to_owned(), b.to_owned()))
                    .ok_or_else(|| bad(&format!("merge '{m}' is not two tokens")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let bpe = BPE::builder()
            .vocab_and_merges(vocab, merges)
            .build()
            .map_err(|e| TokenizerError::Tokenizers(e.to_string()))?;
        let mut inner = tokenizers::Tokenizer::new(bpe);
        inner.with_pre_tokenizer(Some(pre_tokenizer(g.string("tokenizer.ggml.pre").ok())));
        inner.with_decoder(Some(ByteLevelDecoder::default()));
        let control: Vec<u32> = (0..tokens.len())
            .filter(|&i| types.get(i) == Some(&3))
            .map(|i| i as u32)
            .collect();
        let added: Vec<AddedToken> = control
            .iter()
            .map(|&i| AddedToken::from(tokens[i as usize].to_string(), true))
            .collect();
        inner
            .add_special_tokens(added)
            .map_err(|e| TokenizerError::Tokenizers(e.to_string()))?;
        let id = |k: &str| g.usize(k).ok().map(|v| v as u32);
        Ok(Self {
            inner,
            bos: id("tokenizer.ggml.bos_token_id"),
            eos: id("tokenizer.ggml.eos_token_id"),
            control,
        })
    }

    /// Token ids of `text`; special tokens written in it are recognized. No BOS is added
    /// (SmolLM2 and Qwen2.5 do not use one).
    pub fn encode(&self, text: &str) -> Result<Vec<u32>, TokenizerError> {
        self.inner
            .encode_fast(text, false)
            .map(|e| e.get_ids().to_vec())
            .map_err(|e| TokenizerError::Tokenizers(e.to_string()))
    }

    /// The text of `ids`, special tokens included.
    pub fn decode(&self, ids: &[u32]) -> Result<String, TokenizerError> {
        self.inner
            .decode(ids, false)
            .map_err(|e| TokenizerError::Tokenizers(e.to_string()))
    }

    /// The id of a token's exact text, e.g. `"<|im_end|>"`.
    pub fn token_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    pub fn bos(&self) -> Option<u32> {
        self.bos
    }

    pub fn eos(&self) -> Option<u32> {
        self.eos
    }

    /// Control tokens: generation stops at any of them.
    pub fn control_tokens(&self) -> &[u32] {
        &self.control
    }
}

/// The pre-tokenizer of llama.cpp's `pre` type: SmolLM2's splits digits one by one before
/// the GPT-2 regex, as its original tokenizer does.
fn pre_tokenizer(pre: Option<&str>) -> PreTokenizerWrapper {
    let byte_level = ByteLevel::new(false, true, true);
    match pre {
        Some("smollm") => Sequence::new(vec![Digits::new(true).into(), byte_level.into()]).into(),
        _ => byte_level.into(),
    }
}

fn strings(v: &[Value]) -> Option<Vec<&str>> {
    v.iter()
        .map(|x| match x {
            Value::String(s) => Some(s.as_str()),
            _ => None,
        })
        .collect()
}

fn int(v: &Value) -> Option<i64> {
    match v {
        Value::I32(x) => Some(*x as i64),
        Value::U32(x) => Some(*x as i64),
        Value::I8(x) => Some(*x as i64),
        Value::U8(x) => Some(*x as i64),
        Value::I64(x) => Some(*x),
        _ => None,
    }
}
