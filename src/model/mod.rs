//! The language-model backbone: GGUF files mapped in place, and the decoder that runs on them.

pub mod gguf;
