//! Bounded, seeded fuzzing of decoders of outside bytes (checkpoints, datasets, wire
//! messages, plugin specs): corrupted variants of valid inputs are fed to a decoder, which
//! must answer each with a value or an error, never a panic.
//!
//! A run of [`fuzz`] is a unit test like any other: the same seed gives the same inputs, so a
//! failure reproduces, and the case count is bounded so it runs in seconds. It returns a
//! [`Tally`] of how many inputs were tried and how many the decoder accepted or refused;
//! the tests print it, and docs/RESULTS.md ("Reliability") lists them.
//!
//! ```
//! let valid = vec![br#"{"steps": 3}"#.to_vec()];
//! let tally = wm_core::mutate::fuzz("json", &valid, 500, 1, |b| {
//!     serde_json::from_slice::<serde_json::Value>(b).is_ok()
//! });
//! assert_eq!(tally.cases, 500);
//! assert!(tally.refused > 0);
//! ```

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::panic::{AssertUnwindSafe, catch_unwind};

/// What one fuzz run tried.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Tally {
    /// Inputs fed to the decoder.
    pub cases: usize,
    /// Inputs it decoded (a corruption may still be a valid input).
    pub accepted: usize,
    /// Inputs it refused with an error.
    pub refused: usize,
}

impl std::fmt::Display for Tally {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} inputs, {} accepted, {} refused, none panicked",
            self.cases, self.accepted, self.refused
        )
    }
}

/// Returns a corrupted copy of `valid`: bytes overwritten, the input cut short, random
/// bytes inserted, a run of bytes repeated, or a run of decimal digits (a length or a size
/// in a text header) replaced by a huge number.
pub fn mutate(valid: &[u8], rng: &mut dyn rand::RngCore) -> Vec<u8> {
    let mut b = valid.to_vec();
    if b.is_empty() {
        return (0..rng.random_range(0..64)).map(|_| rng.random()).collect();
    }
    // Half the places fall in the first 4 KiB, where headers, lengths and magics live (the
    // rest of a large checkpoint is numbers, whose corruption a decoder need not notice).
    let head = b.len().min(4096);
    let place = |rng: &mut dyn rand::RngCore, end: usize| {
        if rng.random() {
            rng.random_range(0..end.min(head))
        } else {
            rng.random_range(0..end)
        }
    };
    match rng.random_range(0..6) {
        0 => {
            for _ in 0..rng.random_range(1..8) {
                let k = place(rng, b.len());
                b[k] = rng.random();
            }
        }
        1 => b.truncate(place(rng, b.len())),
        2 => {
            let at = place(rng, b.len() + 1);
            let junk: Vec<u8> = (0..rng.random_range(1..32)).map(|_| rng.random()).collect();
            b.splice(at..at, junk);
        }
        3 => {
            let from = place(rng, b.len());
            let to = rng.random_range(from..=b.len().min(from + 64));
            let run = b[from..to].to_vec();
            let at = place(rng, b.len() + 1);
            b.splice(at..at, run);
        }
        4 => {
            // A number in a text header: the first digit run at or after a random place.
            let start = place(rng, b.len());
            if let Some(i) = (start..b.len()).find(|&i| b[i].is_ascii_digit()) {
                let j = (i..b.len()).find(|&j| !b[j].is_ascii_digit()).unwrap_or(b.len());
                let huge = ["18446744073709551615", "4294967296", "99999999999", "0", "-1"];
                let with = huge[rng.random_range(0..huge.len())].as_bytes().to_vec();
                b.splice(i..j, with);
            } else {
                let k = rng.random_range(0..b.len());
                b[k] = rng.random();
            }
        }
        _ => {
            // The first bytes (a length prefix, a magic, a version) overwritten.
            let n = b.len().min(rng.random_range(1..16));
            for x in &mut b[..n] {
                *x = rng.random();
            }
        }
    }
    b
}

/// Feeds `cases` corruptions of the `valid` samples (taken in turn, each mutated with a
/// generator seeded by `seed`) to `decode`, which returns whether it accepted the input.
/// Panics, naming the case and the input's first bytes, if `decode` panics on one.
pub fn fuzz(name: &str, valid: &[Vec<u8>], cases: usize, seed: u64, mut decode: impl FnMut(&[u8]) -> bool) -> Tally {
    assert!(!valid.is_empty(), "fuzz `{name}` needs at least one valid sample");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut tally = Tally::default();
    for case in 0..cases {
        let input = mutate(&valid[case % valid.len()], &mut rng);
        match catch_unwind(AssertUnwindSafe(|| decode(&input))) {
            Ok(true) => tally.accepted += 1,
            Ok(false) => tally.refused += 1,
            Err(_) => panic!(
                "fuzz `{name}`: case {case} (seed {seed}) panicked the decoder; its first bytes: {:02x?}",
                &input[..input.len().min(96)]
            ),
        }
        tally.cases += 1;
    }
    eprintln!("fuzz {name}: {tally}");
    tally
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_seed_gives_the_same_inputs() {
        let valid = vec![b"{\"len\": 12, \"shape\": [3, 4]}".to_vec()];
        let inputs = |seed| {
            let mut v = Vec::new();
            fuzz("record", &valid, 200, seed, |b| {
                v.push(b.to_vec());
                true
            });
            v
        };
        assert_eq!(inputs(5), inputs(5));
        assert_ne!(inputs(5), inputs(6));
    }

    #[test]
    fn every_case_is_counted_and_most_differ_from_the_sample() {
        let valid = vec![b"chunk 0123 of 4567 bytes".to_vec()];
        let t = fuzz("equal", &valid, 1000, 2, |b| b == valid[0].as_slice());
        assert_eq!(t.cases, 1000);
        assert_eq!(t.accepted + t.refused, 1000);
        assert!(t.refused > 900, "{t}");
    }

    #[test]
    #[should_panic(expected = "panicked the decoder")]
    fn a_decoder_that_panics_fails_the_run() {
        let valid = vec![vec![1u8, 2, 3, 4]];
        fuzz("indexing", &valid, 100, 3, |b| b[3] == 4);
    }
}
