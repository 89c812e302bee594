//! The `#[repr(C)]` payloads of the daemon's services: fixed-size, plain integers and byte
//! arrays only, so that a C++ struct or a Python `ctypes.Structure` with the same fields in the
//! same order has the same layout (`tools/nesypr_client.py` is one). Text travels as UTF-8 in a
//! byte array with its length beside it; the arrays' sizes are the documented limits
//! (docs/ipc.md). iceoryx2 checks the type name, size and alignment when a process opens a
//! service, so a process built against another layout is refused at `open`, never misread:
//! the `.v1` in each type name is bumped with any layout change.

use std::mem::MaybeUninit;

use iceoryx2::prelude::ZeroCopySend;

/// Longest domain name (the `(domain NAME)` of its PDDL file), in bytes.
pub const DOMAIN_MAX: usize = 64;
/// Longest `:objects` body, in bytes (largest on the assets: 656).
pub const OBJECTS_MAX: usize = 2048;
/// Longest `:init` body, the observation facts, in bytes (largest on the assets: 6,381, a
/// VirtualHome problem).
pub const INIT_MAX: usize = 12288;
/// Longest `:goal` body, in bytes (largest on the assets: 366).
pub const GOAL_MAX: usize = 1024;
/// Longest response text: the plan, one action per line, or the error message.
pub const TEXT_MAX: usize = 4096;

/// A plan request: one task for the daemon to plan. Each `*_len` says how many bytes of the
/// array beside it are used; the rest is ignored. The sections are PDDL as it would stand
/// inside `(:objects ...)`, `(:init ...)` and `(:goal ...)` of a problem file.
#[derive(Debug, ZeroCopySend)]
#[type_name("nesypr::PlanRequest.v1")]
#[repr(C)]
pub struct PlanRequest {
    /// Chosen by the client, unique per daemon among the tasks awaiting feedback; the
    /// executor's feedback names it.
    pub task_id: u64,
    pub domain_len: u32,
    pub objects_len: u32,
    pub init_len: u32,
    pub goal_len: u32,
    pub domain: [u8; DOMAIN_MAX],
    pub objects: [u8; OBJECTS_MAX],
    pub init: [u8; INIT_MAX],
    pub goal: [u8; GOAL_MAX],
}

/// What became of a request (`PlanResponse::status`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Status {
    /// `text` is the plan, one action `name arg ...` per line.
    Planned = 0,
    /// The daemon's queue was full; nothing was done, send it again later.
    Busy = 1,
    /// A section is not UTF-8, not balanced, or not PDDL the domain accepts; `text` says
    /// which and where.
    Malformed = 2,
    /// A length field exceeds its array.
    Oversized = 3,
    /// No bundle of the daemon serves the named domain; `text` lists those it serves.
    UnknownDomain = 4,
    /// The runtime failed on a well-formed task (`text`: why).
    Failed = 5,
    /// The daemon is stopping (SIGTERM / SIGINT) and will not plan it.
    ShuttingDown = 6,
}

impl Status {
    /// The status of a wire value, `None` for a value no daemon sends.
    pub fn from_u32(v: u32) -> Option<Status> {
        use Status::*;
        [
            Planned,
            Busy,
            Malformed,
            Oversized,
            UnknownDomain,
            Failed,
            ShuttingDown,
        ]
        .into_iter()
        .find(|s| *s as u32 == v)
    }
}

/// The daemon's one answer to a request. Times are nanoseconds measured by the daemon:
/// `handled_ns` from taking the request off the service to sending this response, so that a
/// client's round trip minus `handled_ns` is the IPC cost.
#[derive(Debug, ZeroCopySend)]
#[type_name("nesypr::PlanResponse.v1")]
#[repr(C)]
pub struct PlanResponse {
    pub task_id: u64,
    /// A `Status` value.
    pub status: u32,
    /// Lines in `text` when `status` is `Planned`.
    pub actions: u32,
    pub text_len: u32,
    /// Prompt tokens (task part) and generated tokens.
    pub tokens_in: u32,
    pub tokens_out: u32,
    /// The plan run on the request's own problem by the PDDL simulator: steps applicable in
    /// order from the observation, and top-level goal conjuncts met in the state reached.
    pub steps_applicable: u32,
    pub goals_met: u32,
    pub goals_total: u32,
    /// 1 when the plan is valid and reaches the goal of the request's problem.
    pub goal_reached: u32,
    pub _reserved: u32,
    pub queued_ns: u64,
    pub prefill_ns: u64,
    pub reconstruct_ns: u64,
    pub decode_ns: u64,
    pub handled_ns: u64,
    pub text: [u8; TEXT_MAX],
}

/// An executor's verdict on a planned task: the banks learn from it (M+ on success, M- on
/// failure).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("nesypr::Feedback.v1")]
#[repr(C)]
pub struct Feedback {
    pub task_id: u64,
    /// 1 success, 0 failure.
    pub success: u32,
    pub _reserved: u32,
}

/// What became of a feedback (`FeedbackAck::status`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum AckStatus {
    /// The banks hold it, committed to the bank file: it survives a crash from now on.
    Applied = 0,
    /// No planned task awaits feedback under that id (never planned, already answered, or
    /// forgotten after too many newer tasks).
    UnknownTask = 1,
    /// The runtime refused it (bank file error); it was not applied.
    Failed = 2,
    /// The daemon's feedback queue was full; send it again.
    Busy = 3,
}

impl AckStatus {
    /// The status of a wire value, `None` for a value no daemon sends.
    pub fn from_u32(v: u32) -> Option<AckStatus> {
        use AckStatus::*;
        [Applied, UnknownTask, Failed, Busy]
            .into_iter()
            .find(|s| *s as u32 == v)
    }
}

/// The daemon's answer to one feedback, published to every executor (each picks its own by
/// `task_id`).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("nesypr::FeedbackAck.v1")]
#[repr(C)]
pub struct FeedbackAck {
    pub task_id: u64,
    /// An `AckStatus` value.
    pub status: u32,
    pub _reserved: u32,
    /// When `Applied`: the bank event that holds it (`Banks::seq` after it); every event up
    /// to this one survives a crash of the daemon.
    pub seq: u64,
}

/// Payloads for which all-zero bytes are a valid value: only integers and byte arrays.
///
/// # Safety
/// Implement only for `#[repr(C)]` structs made of integers and arrays of integers.
pub unsafe trait Zeroable: Sized {}
// SAFETY: each is #[repr(C)] and holds only integers and integer arrays.
unsafe impl Zeroable for PlanRequest {}
// SAFETY: as above.
unsafe impl Zeroable for PlanResponse {}

/// Zeroes a loaned, uninitialized payload in place and returns it initialized: the payloads
/// are 15 KiB and 4 KiB, too big to build on the stack and copy for every request.
pub fn zero_in_place<T: Zeroable>(slot: &mut MaybeUninit<T>) -> &mut T {
    // SAFETY: `T: Zeroable` says all-zero bytes are a valid `T`.
    unsafe {
        slot.as_mut_ptr().write_bytes(0, 1);
        slot.assume_init_mut()
    }
}

/// A text field that did not fit its array.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field} is {len} bytes, the limit is {max}")]
pub struct TooLong {
    pub field: &'static str,
    pub len: usize,
    pub max: usize,
}

/// Copies `text` into `dst` and returns its length for the `*_len` field.
pub fn put(field: &'static str, dst: &mut [u8], text: &str) -> Result<u32, TooLong> {
    let b = text.as_bytes();
    if b.len() > dst.len() {
        return Err(TooLong {
            field,
            len: b.len(),
            max: dst.len(),
        });
    }
    dst[..b.len()].copy_from_slice(b);
    Ok(b.len() as u32)
}

/// Like `put`, but cuts `text` at a character boundary to fit (error messages).
pub fn put_truncated(dst: &mut [u8], text: &str) -> u32 {
    let mut n = text.len().min(dst.len());
    while !text.is_char_boundary(n) {
        n -= 1;
    }
    dst[..n].copy_from_slice(&text.as_bytes()[..n]);
    n as u32
}

/// The used bytes of a field, or `None` when its length exceeds the array.
pub fn used(src: &[u8], len: u32) -> Option<&[u8]> {
    src.get(..len as usize)
}

impl PlanRequest {
    /// Fills a zeroed request; fails, leaving it partly written, if a section is too long.
    pub fn fill(
        &mut self,
        task_id: u64,
        domain: &str,
        objects: &str,
        init: &str,
        goal: &str,
    ) -> Result<(), TooLong> {
        self.task_id = task_id;
        self.domain_len = put("domain name", &mut self.domain, domain)?;
        self.objects_len = put(":objects", &mut self.objects, objects)?;
        self.init_len = put(":init", &mut self.init, init)?;
        self.goal_len = put(":goal", &mut self.goal, goal)?;
        Ok(())
    }
}

impl PlanResponse {
    /// The used part of `text` as a string (lossy: a daemon only writes UTF-8).
    pub fn text(&self) -> std::borrow::Cow<'_, str> {
        String::from_utf8_lossy(used(&self.text, self.text_len).unwrap_or(&self.text))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{align_of, offset_of, size_of};

    /// The layout other languages rely on (docs/ipc.md, tools/nesypr_client.py): a change here
    /// is a wire-format change and needs a new `.vN` type name.
    #[test]
    fn layouts_are_the_documented_ones() {
        assert_eq!(size_of::<PlanRequest>(), 15448);
        assert_eq!(align_of::<PlanRequest>(), 8);
        assert_eq!(offset_of!(PlanRequest, task_id), 0);
        assert_eq!(offset_of!(PlanRequest, domain_len), 8);
        assert_eq!(offset_of!(PlanRequest, objects_len), 12);
        assert_eq!(offset_of!(PlanRequest, init_len), 16);
        assert_eq!(offset_of!(PlanRequest, goal_len), 20);
        assert_eq!(offset_of!(PlanRequest, domain), 24);
        assert_eq!(offset_of!(PlanRequest, objects), 88);
        assert_eq!(offset_of!(PlanRequest, init), 2136);
        assert_eq!(offset_of!(PlanRequest, goal), 14424);

        assert_eq!(size_of::<PlanResponse>(), 4184);
        assert_eq!(align_of::<PlanResponse>(), 8);
        assert_eq!(offset_of!(PlanResponse, status), 8);
        assert_eq!(offset_of!(PlanResponse, actions), 12);
        assert_eq!(offset_of!(PlanResponse, text_len), 16);
        assert_eq!(offset_of!(PlanResponse, tokens_in), 20);
        assert_eq!(offset_of!(PlanResponse, tokens_out), 24);
        assert_eq!(offset_of!(PlanResponse, steps_applicable), 28);
        assert_eq!(offset_of!(PlanResponse, goals_met), 32);
        assert_eq!(offset_of!(PlanResponse, goals_total), 36);
        assert_eq!(offset_of!(PlanResponse, goal_reached), 40);
        assert_eq!(offset_of!(PlanResponse, queued_ns), 48);
        assert_eq!(offset_of!(PlanResponse, prefill_ns), 56);
        assert_eq!(offset_of!(PlanResponse, reconstruct_ns), 64);
        assert_eq!(offset_of!(PlanResponse, decode_ns), 72);
        assert_eq!(offset_of!(PlanResponse, handled_ns), 80);
        assert_eq!(offset_of!(PlanResponse, text), 88);

        assert_eq!(size_of::<Feedback>(), 16);
        assert_eq!(offset_of!(Feedback, success), 8);
        assert_eq!(size_of::<FeedbackAck>(), 24);
        assert_eq!(offset_of!(FeedbackAck, status), 8);
        assert_eq!(offset_of!(FeedbackAck, seq), 16);
        // iceoryx2 matches these names across languages.
        // SAFETY: type_name only returns the derive's string.
        let names = unsafe {
            [
                <PlanRequest as ZeroCopySend>::type_name(),
                <PlanResponse as ZeroCopySend>::type_name(),
                <Feedback as ZeroCopySend>::type_name(),
                <FeedbackAck as ZeroCopySend>::type_name(),
            ]
        };
        assert_eq!(
            names,
            [
                "nesypr::PlanRequest.v1",
                "nesypr::PlanResponse.v1",
                "nesypr::Feedback.v1",
                "nesypr::FeedbackAck.v1"
            ]
        );
    }

    #[test]
    fn fields_round_trip_and_overflow_is_refused() {
        let mut slot = Box::new(MaybeUninit::<PlanRequest>::uninit());
        let r = zero_in_place(&mut slot);
        r.fill(7, "minecraft", "a - t", "(p a)", "(q a)").unwrap();
        assert_eq!(used(&r.domain, r.domain_len), Some(&b"minecraft"[..]));
        assert_eq!(used(&r.init, r.init_len), Some(&b"(p a)"[..]));
        let long = "x".repeat(GOAL_MAX + 1);
        let e = r.fill(7, "minecraft", "", "", &long).unwrap_err();
        assert_eq!(
            e,
            TooLong {
                field: ":goal",
                len: GOAL_MAX + 1,
                max: GOAL_MAX
            }
        );
        r.init_len = INIT_MAX as u32 + 1;
        assert_eq!(used(&r.init, r.init_len), None);
    }

    #[test]
    fn truncation_keeps_utf8() {
        let mut dst = [0u8; 5];
        let n = put_truncated(&mut dst, "abcdé");
        assert_eq!(n, 4);
        assert_eq!(&dst[..4], b"abcd");
    }

    #[test]
    fn statuses_round_trip() {
        for v in 0..7 {
            assert_eq!(Status::from_u32(v).map(|s| s as u32), Some(v));
        }
        assert_eq!(Status::from_u32(7), None);
        for v in 0..4 {
            assert_eq!(AckStatus::from_u32(v).map(|s| s as u32), Some(v));
        }
        assert_eq!(AckStatus::from_u32(4), None);
    }
}
