//! The language-model backbone: GGUF files mapped in place, the quantized kernels, the
//! llama/qwen2 decoder with its KV caches, the tokenizer, and greedy generation.

pub mod device;
#[cfg(feature = "cuda")]
mod fused;
pub mod generate;
pub mod gguf;
pub mod kv_cache;
pub mod llama;
pub mod quant;
pub mod tokenizer;
