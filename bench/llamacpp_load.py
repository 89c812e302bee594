"""Loads a GGUF with llama-cpp-python for the reference runs (parity fixtures, benchmarks).

llama.cpp's extra buffer types (weight repacking, AMX) stay off: on this workplace's VMs
their AMX kernels die with an illegal instruction although the CPU reports AMX, so every
recorded llama.cpp figure uses its plain CPU kernels (AVX2/AVX-512 as built natively)."""
import llama_cpp
import llama_cpp.llama


def load(path, threads, n_ctx=1024, logits_all=False):
    default = llama_cpp.llama_model_default_params

    def params():
        p = default()
        p.use_extra_bufts = False
        return p

    llama_cpp.llama.llama_cpp.llama_model_default_params = params
    try:
        return llama_cpp.Llama(model_path=str(path), n_ctx=n_ctx, n_threads=threads,
                               n_threads_batch=threads, n_batch=512, use_mmap=True,
                               logits_all=logits_all, verbose=False)
    finally:
        llama_cpp.llama.llama_cpp.llama_model_default_params = default
