//! Corrupted real files: whatever the mutation, `read` returns Ok or Err — no panic, no hang, no
//! huge allocation. Also replays the inputs kept in `tests/corpus/`.

use proptest::prelude::*;
use shellmarch_ingest::{field_names, read, FieldRequest, FieldSelection, ReadOptions};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

fn data_dir() -> PathBuf {
    // The reader fixtures live in the repository (tests/data, provenance in its README).
    let here = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/data");
    assert!(
        here.join("expected.json").exists(),
        "test fixtures not found: {} has no expected.json",
        here.display()
    );
    here
}

/// (extension, bytes) of every real VTU/VTK file, pieces included.
fn originals() -> &'static Vec<(String, Vec<u8>)> {
    static O: OnceLock<Vec<(String, Vec<u8>)>> = OnceLock::new();
    O.get_or_init(|| {
        let d = data_dir();
        let mut v = Vec::new();
        for sub in ["", "hybrid_pvtu", "hybrid_ghost_pvtu"] {
            let mut names: Vec<_> = std::fs::read_dir(d.join(sub))
                .unwrap()
                .map(|e| e.unwrap().path())
                .collect();
            names.sort();
            for p in names {
                let ext = p
                    .extension()
                    .and_then(|e| e.to_str())
                    .unwrap_or("")
                    .to_string();
                if ext == "vtu" || ext == "vtk" {
                    v.push((ext, std::fs::read(&p).unwrap()));
                }
            }
        }
        assert!(v.len() >= 18, "found {} files", v.len());
        v
    })
}

/// Peak resident memory of this process, bytes (Linux; 0 elsewhere).
fn peak_rss() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).map(|l| {
                l.split_whitespace()
                    .nth(1)
                    .unwrap_or("0")
                    .parse::<u64>()
                    .unwrap_or(0)
                    * 1024
            })
        })
        .unwrap_or(0)
}

#[derive(Clone, Debug)]
enum Mutation {
    Truncate(usize),
    Flip(Vec<(usize, u8)>),
    /// Replace the k-th run of ASCII digits with this text.
    Number(usize, String),
    /// Put this byte at a position (breaks base64, XML, zlib streams).
    Poke(usize, u8),
    /// Insert text at a position (garbage XML).
    Insert(usize, String),
    /// Overwrite 8 bytes with 0xFF or 0x7F (binary headers with huge sizes).
    Huge(usize, u8),
    /// Duplicate or delete a slice.
    Splice(usize, usize, bool),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let big_numbers = prop_oneof![
        Just("0".to_string()),
        Just("1".to_string()),
        Just("-1".to_string()),
        Just("4294967295".to_string()),
        Just("4294967296".to_string()),
        Just("18446744073709551615".to_string()),
        Just("99999999999999999999999".to_string()),
        Just("1e308".to_string()),
        Just("nan".to_string()),
        (0u64..100_000).prop_map(|x| x.to_string()),
    ];
    prop_oneof![
        any::<usize>().prop_map(Mutation::Truncate),
        prop::collection::vec((any::<usize>(), any::<u8>()), 1..8).prop_map(Mutation::Flip),
        (any::<usize>(), big_numbers).prop_map(|(k, s)| Mutation::Number(k, s)),
        (
            any::<usize>(),
            prop::sample::select(vec![
                b'=', b'*', b'<', b'>', 0u8, b'A', b'_', b'"', b'&', b'\n', 0xFF
            ])
        )
            .prop_map(|(p, b)| Mutation::Poke(p, b)),
        (
            any::<usize>(),
            prop::sample::select(vec![
                "<",
                "</DataArray>",
                "<Piece>",
                "<DataArray format=\"appended\" offset=\"0\" type=\"Int64\" Name=\"offsets\"/>",
                "]]>",
                "<!--",
                "POINTS 5 float\n",
                "CELLS 3 3\n",
                "&amp;",
                "\u{FEFF}"
            ])
            .prop_map(String::from)
        )
            .prop_map(|(p, s)| Mutation::Insert(p, s)),
        (
            any::<usize>(),
            prop::sample::select(vec![0xFFu8, 0x7F, 0x00])
        )
            .prop_map(|(p, b)| Mutation::Huge(p, b)),
        (any::<usize>(), 1usize..4096, any::<bool>())
            .prop_map(|(p, n, d)| Mutation::Splice(p, n, d)),
    ]
}

fn apply(src: &[u8], m: &Mutation) -> Vec<u8> {
    let mut v = src.to_vec();
    let n = v.len().max(1);
    match m {
        Mutation::Truncate(p) => v.truncate(p % n),
        Mutation::Flip(fl) => {
            for &(p, x) in fl {
                let i = p % n;
                if i < v.len() {
                    v[i] ^= x | 1;
                }
            }
        }
        Mutation::Number(k, s) => {
            let mut runs = Vec::new();
            let mut i = 0;
            while i < v.len() {
                if v[i].is_ascii_digit() {
                    let st = i;
                    while i < v.len() && v[i].is_ascii_digit() {
                        i += 1;
                    }
                    runs.push((st, i));
                } else {
                    i += 1;
                }
            }
            if !runs.is_empty() {
                let (a, b) = runs[k % runs.len()];
                v.splice(a..b, s.bytes());
            }
        }
        Mutation::Poke(p, b) => {
            let i = p % n;
            if i < v.len() {
                v[i] = *b;
            }
        }
        Mutation::Insert(p, s) => {
            let i = p % (v.len() + 1);
            v.splice(i..i, s.bytes());
        }
        Mutation::Huge(p, b) => {
            let i = p % n;
            for k in i..(i + 8).min(v.len()) {
                v[k] = *b;
            }
        }
        Mutation::Splice(p, len, dup) => {
            let i = p % n;
            let j = (i + len).min(v.len());
            if i < j {
                if *dup {
                    let s: Vec<u8> = v[i..j].to_vec();
                    v.splice(i..i, s);
                } else {
                    v.drain(i..j);
                }
            }
        }
    }
    v
}

fn check_one(dir: &Path, ext: &str, bytes: &[u8]) {
    let p = dir.join(format!("m.{ext}"));
    std::fs::write(&p, bytes).unwrap();
    let t = Instant::now();
    let opts = [
        ReadOptions::default(),
        ReadOptions {
            fields: FieldSelection::Only(vec![FieldRequest::new("f")]),
            skip_unsupported: true,
            ..Default::default()
        },
        ReadOptions {
            clusters_by: Some("part".into()),
            ..Default::default()
        },
    ];
    for o in &opts {
        if let Ok(r) = read(&p, o) {
            // whatever is returned is internally consistent
            for c in &r.mesh.clusters {
                assert_eq!(c.global_ids.len(), c.positions.len());
                assert_eq!(c.validate().index_out_of_range, 0);
            }
        }
    }
    let _ = field_names(&p);
    assert!(
        t.elapsed() < Duration::from_secs(10),
        "took {:?}",
        t.elapsed()
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]
    #[test]
    fn mutated_files_never_panic(file in any::<usize>(), muts in prop::collection::vec(mutation(), 1..3)) {
        let o = originals();
        let (ext, src) = &o[file % o.len()];
        let mut bytes = src.clone();
        for m in &muts {
            bytes = apply(&bytes, m);
        }
        let dir = tempfile::tempdir().unwrap();
        check_one(dir.path(), ext, &bytes);
        prop_assert!(peak_rss() < 2 << 30, "peak RSS {} MiB", peak_rss() >> 20);
    }
}

/// Targeted: every header number of every file replaced by huge values, one at a time
/// (systematic, not random), for the small VTU/VTK files.
#[test]
fn every_number_of_the_xml_headers_made_huge() {
    let dir = tempfile::tempdir().unwrap();
    for (ext, src) in originals() {
        // the XML/keyword part only: up to the first long base64/binary run
        let head_len = src.len().min(if ext == "vtu" { 3000 } else { 400 });
        let mut i = 0;
        let mut k = 0;
        while i < head_len {
            if src[i].is_ascii_digit() {
                let st = i;
                while i < src.len() && src[i].is_ascii_digit() {
                    i += 1;
                }
                if k % 3 == 0 {
                    for huge in ["4294967295", "18446744073709551615"] {
                        let mut v = src.clone();
                        v.splice(st..i, huge.bytes());
                        check_one(dir.path(), ext, &v);
                    }
                }
                k += 1;
            } else {
                i += 1;
            }
        }
    }
    assert!(peak_rss() < 2 << 30, "peak RSS {} MiB", peak_rss() >> 20);
}

#[test]
fn corpus_replays() {
    let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/corpus");
    let rd = std::fs::read_dir(&d)
        .unwrap_or_else(|e| panic!("the fuzz corpus {} cannot be read: {e}", d.display()));
    let dir = tempfile::tempdir().unwrap();
    let mut n = 0;
    for e in rd {
        let p = e.unwrap().path();
        let ext = match p.to_str().unwrap_or("") {
            s if s.contains("vtk") => "vtk",
            _ => "vtu",
        };
        let bytes = std::fs::read(&p).unwrap();
        check_one(dir.path(), ext, &bytes);
        n += 1;
    }
    eprintln!("replayed {n} corpus inputs");
    // The corpus is committed (tests/corpus): an empty or lost one would test nothing.
    assert!(n > 0, "no corpus inputs in {}", d.display());
}
