//! A GGUF file mapped into memory, its metadata read once and every tensor's byte range
//! checked against the file, so that later stages can borrow weights from the mapping
//! without copying them and without trusting a truncated download.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::quantized::gguf_file::{Content, TensorInfo, Value};
use memmap2::Mmap;

/// What can go wrong when opening or reading a GGUF file.
#[derive(Debug, thiserror::Error)]
pub enum GgufError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a readable GGUF file ({reason}); pass a .gguf model file")]
    Format { path: PathBuf, reason: String },
    #[error(
        "{path}: truncated GGUF: tensor '{tensor}' ends at byte {end} but the file has {len} bytes; re-fetch it (tools/setup replaces a corrupted asset)"
    )]
    Truncated {
        path: PathBuf,
        tensor: String,
        end: u64,
        len: u64,
    },
    #[error("{path}: metadata key '{key}' is missing or has the wrong type")]
    Metadata { path: PathBuf, key: String },
}

/// A memory-mapped GGUF file with its parsed header. Tensor data stays in the mapping.
pub struct GgufFile {
    path: PathBuf,
    mmap: Arc<Mmap>,
    content: Content,
}

impl GgufFile {
    /// Maps `path` and parses the header; fails if any tensor lies beyond the end of the file.
    pub fn open(path: &Path) -> Result<Self, GgufError> {
        let io = |source| GgufError::Io {
            path: path.to_owned(),
            source,
        };
        let file = std::fs::File::open(path).map_err(io)?;
        // SAFETY: the mapping is read-only; a model file modified while mapped is outside the
        // contract, as for every mmap-based model loader (llama.cpp, candle).
        let mmap = unsafe { Mmap::map(&file) }.map_err(io)?;
        let content =
            Content::read(&mut std::io::Cursor::new(&mmap[..])).map_err(|e| GgufError::Format {
                path: path.to_owned(),
                reason: e.to_string(),
            })?;
        let gguf = Self {
            path: path.to_owned(),
            mmap: Arc::new(mmap),
            content,
        };
        gguf.check_tensor_ranges()?;
        Ok(gguf)
    }

    fn check_tensor_ranges(&self) -> Result<(), GgufError> {
        let len = self.mmap.len() as u64;
        for (name, info) in &self.content.tensor_infos {
            let end = self
                .tensor_range(info)
                .map(|r| r.end as u64)
                .unwrap_or(u64::MAX);
            if end > len {
                return Err(GgufError::Truncated {
                    path: self.path.clone(),
                    tensor: name.clone(),
                    end,
                    len,
                });
            }
        }
        Ok(())
    }

    /// The byte range of a tensor's data inside the mapping, or `None` if it overflows.
    pub fn tensor_range(&self, info: &TensorInfo) -> Option<std::ops::Range<usize>> {
        let elems = info.shape.elem_count();
        let block = info.ggml_dtype.block_size();
        if !elems.is_multiple_of(block) {
            return None;
        }
        let bytes = (elems / block).checked_mul(info.ggml_dtype.type_size())?;
        let start =
            usize::try_from(self.content.tensor_data_offset.checked_add(info.offset)?).ok()?;
        Some(start..start.checked_add(bytes)?)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The whole mapping, shared so that borrowed tensors can outlive this handle.
    pub fn mmap(&self) -> &Arc<Mmap> {
        &self.mmap
    }

    pub fn content(&self) -> &Content {
        &self.content
    }

    /// A metadata value, or an error naming the missing key.
    pub fn value(&self, key: &str) -> Result<&Value, GgufError> {
        self.content
            .metadata
            .get(key)
            .ok_or_else(|| self.missing(key))
    }

    /// An integer metadata value of any integer width.
    pub fn usize(&self, key: &str) -> Result<usize, GgufError> {
        let v = match self.value(key)? {
            Value::U8(v) => Some(*v as u64),
            Value::U16(v) => Some(*v as u64),
            Value::U32(v) => Some(*v as u64),
            Value::U64(v) => Some(*v),
            Value::I8(v) => u64::try_from(*v).ok(),
            Value::I16(v) => u64::try_from(*v).ok(),
            Value::I32(v) => u64::try_from(*v).ok(),
            Value::I64(v) => u64::try_from(*v).ok(),
            _ => None,
        };
        v.and_then(|v| usize::try_from(v).ok())
            .ok_or_else(|| self.missing(key))
    }

    pub fn f32(&self, key: &str) -> Result<f32, GgufError> {
        match self.value(key)? {
            Value::F32(v) => Ok(*v),
            Value::F64(v) => Ok(*v as f32),
            _ => Err(self.missing(key)),
        }
    }

    pub fn string(&self, key: &str) -> Result<&str, GgufError> {
        match self.value(key)? {
            Value::String(s) => Ok(s),
            _ => Err(self.missing(key)),
        }
    }

    pub fn array(&self, key: &str) -> Result<&[Value], GgufError> {
        match self.value(key)? {
            Value::Array(v) => Ok(v),
            _ => Err(self.missing(key)),
        }
    }

    fn missing(&self, key: &str) -> GgufError {
        GgufError::Metadata {
            path: self.path.clone(),
            key: key.to_owned(),
        }
    }
}

/// What `nesypr inspect` prints: the shape of the model and of its tokenizer.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub architecture: String,
    pub name: Option<String>,
    pub layers: usize,
    pub hidden: usize,
    pub feed_forward: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub context_length: usize,
    pub rope_freq_base: f32,
    pub rope_dimensions: Option<usize>,
    pub rope_scaling: Option<String>,
    pub rms_eps: Option<f32>,
    pub vocab_size: usize,
    pub tokenizer_model: String,
    pub tokenizer_pre: Option<String>,
    /// Named special tokens (bos, eos, ...) as (role, id, text).
    pub special_tokens: Vec<(String, usize, String)>,
    /// How many tokens have token_type 3 (control tokens).
    pub control_tokens: usize,
    /// Tensor count per GGML type, sorted by type name.
    pub tensor_types: BTreeMap<String, usize>,
    pub file_bytes: usize,
}

impl Summary {
    pub fn read(g: &GgufFile) -> Result<Self, GgufError> {
        let arch = g.string("general.architecture")?.to_owned();
        let key = |k: &str| format!("{arch}.{k}");
        let tokens = g.array("tokenizer.ggml.tokens")?;
        let token_text = |id: usize| match tokens.get(id) {
            Some(Value::String(s)) => s.clone(),
            _ => String::from("<out of vocabulary>"),
        };
        let mut special_tokens = Vec::new();
        for role in ["bos", "eos", "unknown", "padding", "separator", "eot"] {
            if let Ok(id) = g.usize(&format!("tokenizer.ggml.{role}_token_id")) {
                special_tokens.push((role.to_owned(), id, token_text(id)));
            }
        }
        let control_tokens = g
            .array("tokenizer.ggml.token_type")
            .map(|types| {
                types
                    .iter()
                    .filter(|t| matches!(t, Value::I32(3) | Value::U32(3)))
                    .count()
            })
            .unwrap_or(0);
        let mut tensor_types = BTreeMap::new();
        for info in g.content().tensor_infos.values() {
            *tensor_types
                .entry(format!("{:?}", info.ggml_dtype))
                .or_insert(0) += 1;
        }
        Ok(Self {
            name: g.string("general.name").ok().map(str::to_owned),
            layers: g.usize(&key("block_count"))?,
            hidden: g.usize(&key("embedding_length"))?,
            feed_forward: g.usize(&key("feed_forward_length"))?,
            heads: g.usize(&key("attention.head_count"))?,
            kv_heads: g
                .usize(&key("attention.head_count_kv"))
                .or_else(|_| g.usize(&key("attention.head_count")))?,
            context_length: g.usize(&key("context_length"))?,
            rope_freq_base: g.f32(&key("rope.freq_base")).unwrap_or(10_000.0),
            rope_dimensions: g.usize(&key("rope.dimension_count")).ok(),
            rope_scaling: g.string(&key("rope.scaling.type")).ok().map(str::to_owned),
            rms_eps: g.f32(&key("attention.layer_norm_rms_epsilon")).ok(),
            vocab_size: tokens.len(),
            tokenizer_model: g.string("tokenizer.ggml.model")?.to_owned(),
            tokenizer_pre: g.string("tokenizer.ggml.pre").ok().map(str::to_owned),
            special_tokens,
            control_tokens,
            tensor_types,
            file_bytes: g.mmap().len(),
            architecture: arch,
        })
    }
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let opt = |v: &Option<String>| v.clone().unwrap_or_else(|| "-".into());
        writeln!(f, "name:            {}", opt(&self.name))?;
        writeln!(f, "architecture:    {}", self.architecture)?;
        writeln!(f, "layers:          {}", self.layers)?;
        writeln!(f, "hidden size:     {}", self.hidden)?;
        writeln!(f, "feed-forward:    {}", self.feed_forward)?;
        writeln!(
            f,
            "heads:           {} (KV heads {})",
            self.heads, self.kv_heads
        )?;
        writeln!(f, "context length:  {}", self.context_length)?;
        writeln!(
            f,
            "rope:            freq base {}, dimensions {}, scaling {}",
            self.rope_freq_base,
            self.rope_dimensions
                .map_or_else(|| "-".into(), |d| d.to_string()),
            opt(&self.rope_scaling)
        )?;
        if let Some(eps) = self.rms_eps {
            writeln!(f, "rms norm eps:    {eps:e}")?;
        }
        writeln!(f, "vocabulary:      {}", self.vocab_size)?;
        writeln!(
            f,
            "tokenizer:       {} (pre {}), {} control tokens",
            self.tokenizer_model,
            opt(&self.tokenizer_pre),
            self.control_tokens
        )?;
        for (role, id, text) in &self.special_tokens {
            writeln!(f, "  {role:<9} {id:>6}  {text:?}")?;
        }
        let total: usize = self.tensor_types.values().sum();
        writeln!(f, "tensors:         {total}")?;
        for (ty, n) in &self.tensor_types {
            writeln!(f, "  {ty:<9} {n:>6}")?;
        }
        write!(f, "file size:       {:.1} MB", self.file_bytes as f64 / 1e6)
    }
}
