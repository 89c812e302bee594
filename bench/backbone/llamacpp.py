"""llama.cpp (llama-cpp-python) on the same GGUF, prompt text, thread count and number of
greedy tokens as bench/backbone/main.rs; prints one JSON line in the same form.
Usage: python llamacpp.py GGUF PROMPT_FILE THREADS TOKENS REPEAT"""
import json, os, resource, sys, time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from llamacpp_load import load

gguf, prompt_file, threads, tokens, repeat = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
text = open(prompt_file).read()
llm = load(gguf, threads)
ids = llm.tokenize(text.encode(), add_bos=False, special=True)
best_prefill = best_decode = float("inf")
out = []
for _ in range(max(repeat, 1)):
    llm.reset()
    t0 = time.perf_counter()
    llm.eval(ids)
    best_prefill = min(best_prefill, time.perf_counter() - t0)
    out = [int(np.argmax(llm.scores[llm.n_tokens - 1]))]
    t1 = time.perf_counter()
    while len(out) < tokens:
        llm.eval([out[-1]])
        out.append(int(np.argmax(llm.scores[llm.n_tokens - 1])))
    best_decode = min(best_decode, (time.perf_counter() - t1) / max(len(out) - 1, 1))
print(json.dumps({
    "engine": "llama.cpp (llama-cpp-python %s)" % __import__("llama_cpp").__version__,
    "threads": threads,
    "prompt_tokens": len(ids),
    "generated": len(out),
    "prefill_tok_s": round(len(ids) / best_prefill, 1),
    "decode_tok_s": round(1 / best_decode, 1),
    "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6, 1),
    "text": llm.detokenize(out).decode(errors="replace"),
}))
