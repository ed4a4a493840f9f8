//! Every fuzz target (`wheat3dgs::fuzz::TARGETS`) on its checked-in seed corpus
//! (`fuzz/corpus/<target>/`) and on seeded mutations of it. Each seed must be accepted
//! (so the mutations start deep in the parser); no input may panic, and every rejection must
//! be a one-line, non-empty message. Seeded (ChaCha8, per target), so a failure reproduces;
//! bounded by `MUTATIONS` per seed, so it stops by itself in seconds.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use wheat3dgs::fuzz::{corpus_dir, Harness, TARGETS};

/// Mutated inputs per seed file.
const MUTATIONS: usize = 1000;

/// Tokens that break parsers of numbers and structure.
const TOKENS: &[&[u8]] = &[
    b"0",
    b"-1",
    b"4294967296",
    b"18446744073709551616",
    b"99999999999999999999",
    b"nan",
    b"-inf",
    b"1e308",
    b"-0",
    b"\"\"",
    b"[]",
    b"{}",
    b"null",
    b"\n",
    b"\0",
    b"\xff\xfe",
    b"end_header\n",
    b"element vertex 99\n",
];

fn seeds(target: &str) -> Vec<(String, Vec<u8>)> {
    let dir = corpus_dir(Path::new(env!("CARGO_MANIFEST_DIR")), target);
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| {
            let p = e.unwrap().path();
            (p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap())
        })
        .collect();
    v.sort();
    v
}

/// One to four random edits of `data`: bit flips, interesting bytes and tokens, a number
/// replaced by an extreme one, deletions, duplications, truncation and splices from `other`.
fn mutate(rng: &mut ChaCha8Rng, data: &[u8], other: &[u8]) -> Vec<u8> {
    let mut d = data.to_vec();
    for _ in 0..rng.gen_range(1..=4) {
        let n = d.len();
        let at = if n == 0 { 0 } else { rng.gen_range(0..n) };
        match rng.gen_range(0..8) {
            0 if n > 0 => d[at] ^= 1 << rng.gen_range(0..8),
            1 if n > 0 => d[at] = [0u8, 0xff, 0x7f, 0x80, b' ', b'-', b'9', b'\n'][rng.gen_range(0..8)],
            2 => {
                let t = TOKENS[rng.gen_range(0..TOKENS.len())];
                d.splice(at..at, t.iter().copied());
            }
            3 => {
                // The next digit run from `at` becomes an extreme token.
                if let Some(s) = d[at..].iter().position(u8::is_ascii_digit).map(|s| at + s) {
                    let e = d[s..].iter().position(|c| !c.is_ascii_digit()).map_or(d.len(), |e| s + e);
                    let t = TOKENS[rng.gen_range(0..9)];
                    d.splice(s..e, t.iter().copied());
                }
            }
            4 if n > 0 => {
                let len = rng.gen_range(1..=n.min(64));
                d.drain(at..(at + len).min(n));
            }
            5 if n > 0 => {
                let len = rng.gen_range(1..=n.min(64)).min(n - at);
                let chunk = d[at..at + len].to_vec();
                d.splice(at..at, chunk);
            }
            6 => d.truncate(at),
            _ if !other.is_empty() => {
                let s = rng.gen_range(0..other.len());
                let len = rng.gen_range(1..=(other.len() - s).min(128));
                d.splice(at..at, other[s..s + len].iter().copied());
            }
            _ => {}
        }
    }
    d
}

fn hex_head(b: &[u8]) -> String {
    b.iter().take(96).map(|c| format!("{c:02x}")).collect()
}

#[test]
fn every_target_accepts_its_seeds_and_survives_seeded_mutations() {
    let h = Harness::new().unwrap();
    let mut report = Vec::new();
    let mut findings = Vec::new();
    for (ti, t) in TARGETS.iter().enumerate() {
        let seeds = seeds(t.name);
        assert!(!seeds.is_empty(), "{}: no seed corpus", t.name);
        for (name, s) in &seeds {
            if let Err(e) = (t.run)(&h, s) {
                panic!("{}: seed {name} is rejected: {e}", t.name);
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(0x5eed_0000 + ti as u64);
        let (mut ok, mut rejected) = (0usize, 0usize);
        let start = std::time::Instant::now();
        for (si, (name, s)) in seeds.iter().enumerate() {
            let other = &seeds[(si + 1) % seeds.len()].1;
            for _ in 0..MUTATIONS {
                let input = mutate(&mut rng, s, other);
                match catch_unwind(AssertUnwindSafe(|| (t.run)(&h, &input))) {
                    Ok(Ok(())) => ok += 1,
                    Ok(Err(e)) => {
                        rejected += 1;
                        if e.trim().is_empty() || e.contains('\n') {
                            findings.push(format!("{} (from {name}): error not one line: {e:?}", t.name));
                        }
                    }
                    Err(_) => findings.push(format!(
                        "{} (from {name}): panic on input {}",
                        t.name,
                        hex_head(&input)
                    )),
                }
            }
        }
        assert!(rejected > 0, "{}: no mutation was rejected; the mutator does not reach the parser", t.name);
        report.push(format!(
            "{}: {} seeds, {ok} accepted, {rejected} rejected, {:.2?}",
            t.name,
            seeds.len(),
            start.elapsed()
        ));
    }
    eprintln!("{}", report.join("\n"));
    assert!(findings.is_empty(), "{} findings:\n{}", findings.len(), findings.join("\n"));
}

/// The `cargo fuzz` crate has one target per harness, each calling it by name.
#[test]
fn cargo_fuzz_targets_are_the_harnesses() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let manifest = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
    let mut files: Vec<String> = std::fs::read_dir(root.join("fuzz_targets"))
        .unwrap()
        .map(|e| e.unwrap().path().file_stem().unwrap().to_string_lossy().into_owned())
        .collect();
    files.sort();
    let mut names: Vec<String> = TARGETS.iter().map(|t| t.name.to_string()).collect();
    names.sort();
    assert_eq!(files, names);
    for n in &names {
        let src = std::fs::read_to_string(root.join("fuzz_targets").join(format!("{n}.rs"))).unwrap();
        assert!(src.contains(&format!("fuzz_one(\"{n}\", data)")), "{n}.rs");
        assert!(
            manifest.contains(&format!("name = \"{n}\"\npath = \"fuzz_targets/{n}.rs\"")),
            "{n} in Cargo.toml"
        );
    }
}
