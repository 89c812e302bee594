//! Draft tokens for decoding, looked up in the text so far (prompt lookup, as llama.cpp's
//! lookup decoding): the tokens that followed the latest earlier occurrence of the plan's
//! last few tokens, in the prompt or in the plan itself. A plan names objects and facts of
//! its prompt and repeats its own action lines, so such a guess is often right. The model
//! checks a draft in the same pass that feeds the chosen token (`Decoder::run_on`) and
//! keeps each draft token it would have chosen itself: the plan is the one decoding
//! without drafts gives, in fewer passes over the weights.
//!
//! Buffers are sized at construction: no allocation per token.

/// The text a plan continues, and the lookup of drafts in it.
#[derive(Debug, Clone)]
pub struct Drafter {
    /// Most tokens proposed at once.
    max_draft: usize,
    /// Prompt tokens kept (the newest), and prompt and plan tokens kept.
    max_prompt: usize,
    capacity: usize,
    /// The prompt, then the plan's tokens so far.
    history: Vec<u32>,
}

/// Longest suffix of the text matched (tried first), then shorter ones down to two tokens:
/// one token alone (a parenthesis, a space) matches too much to guess from.
const NGRAM: std::ops::RangeInclusive<usize> = 2..=4;

impl Drafter {
    /// Drafts of up to `max_draft` tokens, looked up in the newest `max_prompt` tokens of
    /// a prompt and in the first `max_plan` tokens of the plan.
    pub fn new(max_draft: usize, max_prompt: usize, max_plan: usize) -> Self {
        Self {
            max_draft,
            max_prompt,
            capacity: max_prompt + max_plan,
            history: Vec::with_capacity(max_prompt + max_plan),
        }
    }

    pub fn max_draft(&self) -> usize {
        self.max_draft
    }

    /// Starts a plan that continues `prompt` (its parts in order: a domain prefix, a task).
    pub fn begin(&mut self, prompt: &[&[u32]]) {
        self.history.clear();
        let total: usize = prompt.iter().map(|p| p.len()).sum();
        let mut skip = total.saturating_sub(self.max_prompt);
        for part in prompt {
            let drop = skip.min(part.len());
            skip -= drop;
            self.history.extend_from_slice(&part[drop..]);
        }
    }

    /// The plan's next tokens, as decided.
    pub fn push(&mut self, tokens: &[u32]) {
        let room = self.capacity - self.history.len();
        self.history
            .extend_from_slice(&tokens[..tokens.len().min(room)]);
    }

    /// Up to `max` (and `max_draft`) tokens that followed the latest earlier occurrence of
    /// the longest suffix of the text that occurred before, into `out` (cleared first).
    pub fn draft(&self, max: usize, out: &mut Vec<u32>) {
        out.clear();
        let (h, max) = (&self.history, max.min(self.max_draft));
        if max == 0 {
            return;
        }
        for n in NGRAM.rev() {
            if h.len() <= n {
                continue;
            }
            let key = &h[h.len() - n..];
            // Latest occurrence that ends before the suffix itself.
            if let Some(at) = (0..h.len() - n).rev().find(|&i| &h[i..i + n] == key) {
                let from = at + n;
                out.extend_from_slice(&h[from..(from + max).min(h.len())]);
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drafted(d: &Drafter, max: usize) -> Vec<u32> {
        let mut out = Vec::new();
        d.draft(max, &mut out);
        out
    }

    #[test]
    fn the_tokens_after_the_latest_occurrence_of_the_longest_suffix_are_proposed() {
        let mut d = Drafter::new(3, 64, 16);
        // "1 2 9 | 5 1 2 3 4 | 7 2 3 8": the suffix "2 3" last occurred before 8's line
        // at "2 3 4"; the longer "7 2 3" never did.
        d.begin(&[&[1, 2, 9], &[5, 1, 2, 3, 4]]);
        d.push(&[7, 2, 3]);
        assert_eq!(drafted(&d, 8), vec![4, 7, 2]);
        assert_eq!(drafted(&d, 1), vec![4]);
        // The suffix "1 2 3" occurred before, at "1 2 3 4": it wins over the shorter
        // "2 3", whose latest occurrence (before 6) would give "6 1 2".
        d.push(&[6, 1, 2, 3]);
        assert_eq!(drafted(&d, 8), vec![4, 7, 2]);
    }

    #[test]
    fn no_draft_without_an_earlier_occurrence_of_two_tokens() {
        let mut d = Drafter::new(4, 64, 16);
        d.begin(&[&[1, 2, 3]]);
        d.push(&[4, 3]);
        assert!(drafted(&d, 4).is_empty());
        d.begin(&[]);
        assert!(drafted(&d, 4).is_empty());
        let mut off = Drafter::new(0, 64, 16);
        off.begin(&[&[1, 2, 1]]);
        off.push(&[2]);
        assert!(drafted(&off, 4).is_empty());
    }

    #[test]
    fn a_draft_ends_where_the_text_ends() {
        let mut d = Drafter::new(8, 64, 16);
        d.begin(&[&[1, 2, 5]]);
        d.push(&[1, 2]);
        assert_eq!(drafted(&d, 8), vec![5, 1, 2]);
    }

    #[test]
    fn the_text_never_outgrows_its_buffer() {
        let mut d = Drafter::new(4, 6, 2);
        let long: Vec<u32> = (0..20).collect();
        d.begin(&[&long[..10], &long[10..]]);
        assert_eq!(d.history, (14..20).collect::<Vec<_>>());
        d.push(&long);
        assert_eq!(d.history, [14, 15, 16, 17, 18, 19, 0, 1]);
    }
}
