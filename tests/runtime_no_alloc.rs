//! No heap allocation per generated token, checked with a counting allocator (every thread,
//! the model's thread pool included) on the real bundle: the planning path's decoding loop
//! — the backbone's forward pass of both branches, the memory module's read of R+ and R-,
//! contrastive choice, constraint masking, drafts and their check — allocates the same for
//! 4 plan tokens as for 24.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

use nesypr::bundle::Bundle;
use nesypr::decode::{Automaton, Constraint, Decoder, Mode, Rule, THETA};
use nesypr::memory::MemoryHook;
use nesypr::model::generate::{Stop, prefill};
use nesypr::model::gguf::GgufFile;
use nesypr::model::kv_cache::KvCache;
use nesypr::model::llama::{Model, Row};
use nesypr::model::tokenizer::Tokenizer;
use nesypr::pddl::{Domain, GroundTask, Problem};
use nesypr::prompt::{self, View};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded to the system allocator unchanged; the counter is an
// atomic, which never allocates.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

#[test]
fn the_contrastive_decoding_loop_allocates_nothing_per_token() {
    let (b, gguf) = Bundle::open(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("models/minecraft"),
        None,
    )
    .unwrap();
    let g = GgufFile::open(&gguf).unwrap();
    let tok = Tokenizer::from_gguf(&g).unwrap();
    let model = Model::load(&g, 2).unwrap();
    let dir = nesypr::assets::dir();
    let d = Domain::from_file(&dir.join("pddlgym/minecraft.pddl")).unwrap();
    let p = Problem::from_file(&dir.join("pddlgym/minecraft_test/test_problem0.pddl"), &d).unwrap();
    let task = GroundTask::new(&d, &p).unwrap();
    let mut tokens = tok.encode(&prompt::domain_part(&d)).unwrap();
    let w0 = tokens.len();
    tokens.extend(
        tok.encode(&prompt::task_part(&d, &p, &View::default()))
            .unwrap(),
    );
    let (body, marker) = tokens.split_at(tokens.len() - 1);

    // The prompt once, memory written from it; the second branch reads another R.
    let mut hook = MemoryHook::new(&b.weights, 2, 1024);
    hook.begin(w0, body.len()).unwrap();
    let draft = nesypr::runtime::GPU_MAX_DRAFT;
    let mut scratch = model.scratch_tail(64, 2, draft + 1);
    let mut cache = KvCache::new(model.config(), body.len());
    prefill(&model, &mut scratch, &mut cache, body, &mut hook).unwrap();
    hook.write().unwrap();
    let units = b.manifest.memory.units;
    let other: Vec<u8> = hook
        .codes()
        .iter()
        .map(|&k| ((k as usize + 1) % units) as u8)
        .collect();
    hook.set_procedure(1, &other).unwrap();
    let shared = cache.freeze();
    let end = tok.token_id(prompt::END).unwrap();
    let automaton = Automaton::new(&task, &tok, end).unwrap();

    let mut allocations = vec![];
    // The first plan warms up: the tile kernels' per-thread buffers are made the first
    // time a thread of the pool runs a batch of a draft's size.
    for (mode, max_tokens) in [
        (Mode::None, 4),
        (Mode::None, 4),
        (Mode::None, 24),
        (Mode::Grammar, 4),
        (Mode::Grammar, 24),
    ] {
        let mut caches: Vec<KvCache> = (0..2)
            .map(|_| KvCache::with_prefix(model.config(), shared.clone(), max_tokens + 1))
            .collect();
        let mut refs: Vec<&mut KvCache> = caches.iter_mut().collect();
        let rows = [0, 1].map(|seq| Row {
            seq,
            token: marker[0],
        });
        model
            .forward(&mut scratch, &rows, &mut refs, &mut hook, true)
            .unwrap();
        let mut dec = Decoder::new(
            Rule::Contrastive { theta: THETA },
            tok.vocab_size(),
            max_tokens,
        );
        dec.drafting(draft, tokens.len());
        // No stop token: mode none runs to the budget.
        let stop = Stop {
            max_tokens,
            tokens: vec![],
        };
        let mut c = (mode != Mode::None).then(|| Constraint::new(&automaton, &task, mode));
        let before = ALLOCATIONS.load(Ordering::SeqCst);
        let out = dec
            .run(
                &model,
                &mut scratch,
                &mut refs,
                &mut hook,
                c.as_mut(),
                &stop,
                &[&tokens],
            )
            .unwrap();
        let n = ALLOCATIONS.load(Ordering::SeqCst) - before;
        hook.check().unwrap();
        if mode == Mode::None {
            assert_eq!(out.tokens.len(), max_tokens);
        }
        allocations.push((mode, out.tokens.len(), n));
    }
    // The plan's token vector, allocated once with its capacity (which also shows that
    // the counter counts), and nothing per token.
    assert!(
        allocations.iter().skip(1).all(|&(_, _, n)| n == 1),
        "{allocations:?}"
    );
}
