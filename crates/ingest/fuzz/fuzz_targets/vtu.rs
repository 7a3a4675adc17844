#![no_main]
use libfuzzer_sys::fuzz_target;
use shellmarch_ingest::{fuzzing::read_bytes, FieldRequest, FieldSelection, ReadOptions};

fuzz_target!(|data: &[u8]| {
    let _ = read_bytes(data, false, &ReadOptions::default());
    let only = ReadOptions {
        fields: FieldSelection::Only(vec![FieldRequest::new("f")]),
        clusters_by: Some("part".into()),
        skip_unsupported: true,
        ..Default::default()
    };
    let _ = read_bytes(data, false, &only);
});
