//! Every rule of FORMAT.md has its own error: one test per kind of bad file, plus property tests
//! that random truncations and byte flips of valid files are always refused, never a panic.

use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use weights::*;

fn header() -> Header {
    Header {
        role: Role::Right,
        layout_hash: 0x0123_4567_89ab_cdef,
        obs_dim: 7,
        ego_dim: 3,
        veh_dim: 2,
        ped_dim: 2,
        veh_tokens: 2,
        ped_tokens: 1,
        action_dim: 2,
        hidden: [5, 4, 0, 0],
        hidden_layers: 2,
        d_model: 4,
        heads: 2,
        action_low: [-6.0, -0.5],
        action_high: [3.0, 0.5],
    }
}

fn file() -> WeightFile {
    let mut f = WeightFile::zeros(header());
    for (k, t) in f.tensors.iter_mut().enumerate() {
        for (j, v) in t.data.iter_mut().enumerate() {
            *v = ((k * 31 + j) % 17) as f32 / 17.0 - 0.5;
        }
    }
    f
}

fn bytes() -> Vec<u8> {
    file().to_bytes().unwrap()
}

fn expect() -> Expectations {
    Expectations::matching(&header())
}

fn parse(b: &[u8]) -> Result<WeightFile, WeightsError> {
    WeightFile::parse(b, &expect())
}

fn put_u32(b: &mut [u8], at: usize, v: u32) {
    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
}

fn put_u64(b: &mut [u8], at: usize, v: u64) {
    b[at..at + 8].copy_from_slice(&v.to_le_bytes());
}

fn get_u64(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().unwrap())
}

/// Applies a change and recomputes the checksum, as a buggy writer would.
fn forged(change: impl FnOnce(&mut Vec<u8>)) -> Vec<u8> {
    let mut b = bytes();
    change(&mut b);
    seal(&mut b);
    b
}

fn entry(i: usize) -> usize {
    HEADER_SIZE + i * TABLE_ENTRY_SIZE
}

fn name(s: &str) -> TensorName {
    TensorName::new(s).unwrap()
}

#[test]
fn a_valid_file_round_trips() {
    let b = bytes();
    assert_eq!(parse(&b).unwrap(), file());
    assert_eq!(WeightFile::parse_header(&b).unwrap(), header());
}

#[test]
fn wrong_magic() {
    let mut b = bytes();
    b[1] ^= 0x20;
    assert_eq!(parse(&b), Err(WeightsError::BadMagic));
    assert_eq!(
        parse(b"PK\x03\x04 not a weight file at all"),
        Err(WeightsError::BadMagic)
    );
}

#[test]
fn unsupported_version() {
    let mut b = bytes();
    put_u32(&mut b, 8, 2);
    assert_eq!(
        parse(&b),
        Err(WeightsError::UnsupportedVersion { found: 2 })
    );
}

#[test]
fn truncated_and_trailing() {
    let b = bytes();
    let n = b.len() as u64;
    assert_eq!(
        parse(&b[..10]),
        Err(WeightsError::Truncated {
            expected: 16,
            actual: 10
        })
    );
    assert_eq!(
        parse(&b[..100]),
        Err(WeightsError::Truncated {
            expected: 256,
            actual: 100
        })
    );
    assert_eq!(
        parse(&b[..b.len() - 1]),
        Err(WeightsError::Truncated {
            expected: n,
            actual: n - 1
        })
    );
    assert_eq!(
        parse(&[]),
        Err(WeightsError::Truncated {
            expected: 16,
            actual: 0
        })
    );
    let mut longer = b.clone();
    longer.push(0);
    assert_eq!(
        parse(&longer),
        Err(WeightsError::TrailingBytes {
            expected: n,
            actual: n + 1
        })
    );
}

#[test]
fn checksum_mismatch() {
    let mut b = bytes();
    let at = b.len() - 100;
    b[at] ^= 1;
    assert!(matches!(
        parse(&b),
        Err(WeightsError::ChecksumMismatch { .. })
    ));
}

#[test]
fn bad_header_fields() {
    let cases: Vec<(Vec<u8>, HeaderField)> = vec![
        (forged(|b| put_u32(b, 12, 128)), HeaderField::HeaderSize),
        (forged(|b| put_u32(b, 32, 3)), HeaderField::Role),
        (forged(|b| b[200] = 1), HeaderField::Reserved),
        (forged(|b| put_u32(b, 60, 3)), HeaderField::ActionDim),
        (forged(|b| put_u32(b, 64, 0)), HeaderField::HiddenLayers),
        (forged(|b| put_u32(b, 64, 5)), HeaderField::HiddenLayers),
        (forged(|b| put_u32(b, 72, 0)), HeaderField::Hidden(1)),
        (forged(|b| put_u32(b, 76, 9)), HeaderField::Hidden(2)),
        (forged(|b| put_u32(b, 36, 0)), HeaderField::ObsDim),
        (forged(|b| put_u32(b, 88, 3)), HeaderField::Heads),
        (forged(|b| put_u32(b, 84, 0)), HeaderField::Heads),
        (forged(|b| put_u64(b, 112, 320)), HeaderField::TableOffset),
        (forged(|b| put_u64(b, 120, 0)), HeaderField::DataOffset),
        (
            forged(|b| {
                let d = get_u64(b, 120);
                put_u64(b, 120, d + 1)
            }),
            HeaderField::DataOffset,
        ),
    ];
    for (b, want) in cases {
        match parse(&b) {
            Err(WeightsError::BadHeader { field, .. }) => assert_eq!(field, want),
            other => panic!("{want}: got {other:?}"),
        }
    }
}

#[test]
fn bad_action_limits() {
    let b = forged(|b| b[92..96].copy_from_slice(&5.0f32.to_le_bytes()));
    assert_eq!(
        parse(&b),
        Err(WeightsError::BadActionLimits {
            action: 0,
            low: 5.0,
            high: 3.0
        })
    );
    let b = forged(|b| b[104..108].copy_from_slice(&f32::NAN.to_le_bytes()));
    assert!(matches!(
        parse(&b),
        Err(WeightsError::BadActionLimits { action: 1, .. })
    ));
}

#[test]
fn dimensions_over_capacity() {
    let b = bytes();
    let mut e = expect();
    e.max_hidden_width = 4;
    assert_eq!(
        WeightFile::parse(&b, &e),
        Err(WeightsError::CapacityExceeded {
            field: HeaderField::Hidden(0),
            value: 5,
            max: 4
        })
    );
    let mut e = expect();
    e.max_d_model = 2;
    assert!(matches!(
        WeightFile::parse(&b, &e),
        Err(WeightsError::CapacityExceeded {
            field: HeaderField::DModel,
            ..
        })
    ));
    let mut e = expect();
    e.max_heads = 1;
    assert!(matches!(
        WeightFile::parse(&b, &e),
        Err(WeightsError::CapacityExceeded {
            field: HeaderField::Heads,
            ..
        })
    ));
}

#[test]
fn layout_hash_and_dimensions_must_be_the_readers() {
    let b = bytes();
    let mut e = expect();
    e.layout_hash = 1;
    assert_eq!(
        WeightFile::parse(&b, &e),
        Err(WeightsError::LayoutHashMismatch {
            file: header().layout_hash,
            reader: 1
        })
    );
    let mut e = expect();
    e.veh_tokens = 8;
    assert_eq!(
        WeightFile::parse(&b, &e),
        Err(WeightsError::LayoutMismatch {
            field: HeaderField::VehTokens,
            file: 2,
            reader: 8
        })
    );
}

#[test]
fn tensor_table_errors() {
    let n = header().tensor_count() as u32;
    assert_eq!(
        parse(&forged(|b| put_u32(b, 108, n + 1))),
        Err(WeightsError::TensorCount {
            expected: n,
            found: n + 1
        })
    );
    assert_eq!(
        parse(&forged(|b| b[entry(2) + 3] = b' ')),
        Err(WeightsError::BadTensorName { entry: 2 })
    );
    assert_eq!(
        parse(&forged(|b| b[entry(2) + 31] = b'x')),
        Err(WeightsError::BadTensorName { entry: 2 })
    );
    let rename = |i: usize, to: &str| {
        forged(|b| {
            b[entry(i)..entry(i) + 32].fill(0);
            b[entry(i)..entry(i) + to.len()].copy_from_slice(to.as_bytes());
        })
    };
    assert_eq!(
        parse(&rename(3, "trunk.7.bias")),
        Err(WeightsError::UnknownTensor {
            name: name("trunk.7.bias")
        })
    );
    assert_eq!(
        parse(&rename(1, "trunk.0.weight")),
        Err(WeightsError::DuplicateTensor {
            name: name("trunk.0.weight")
        })
    );
    assert_eq!(
        parse(&forged(|b| put_u32(b, entry(0) + 36, 6))),
        Err(WeightsError::ShapeMismatch {
            name: name("trunk.0.weight"),
            expected: [5, 7],
            found: [6, 7]
        })
    );
    assert!(matches!(
        parse(&forged(|b| put_u32(b, entry(1) + 32, 2))),
        Err(WeightsError::ShapeMismatch { .. })
    ));
    assert_eq!(
        parse(&forged(|b| put_u64(b, entry(0) + 56, 4))),
        Err(WeightsError::BadTensorLength {
            name: name("trunk.0.weight"),
            expected: 140,
            found: 4
        })
    );
    let off0 = get_u64(&bytes(), entry(0) + 48);
    assert_eq!(
        parse(&forged(|b| put_u64(b, entry(0) + 48, off0 + 4))),
        Err(WeightsError::MisalignedTensor {
            name: name("trunk.0.weight"),
            offset: off0 + 4
        })
    );
    let beyond = bytes().len() as u64 + 64;
    assert!(matches!(
        parse(&forged(|b| put_u64(b, entry(2) + 48, beyond & !63))),
        Err(WeightsError::TensorOutOfBounds { .. })
    ));
    assert!(matches!(
        parse(&forged(|b| put_u64(b, entry(0) + 48, u64::MAX - 63))),
        Err(WeightsError::TensorOutOfBounds { .. })
    ));
    assert!(matches!(
        parse(&forged(|b| put_u64(b, entry(2) + 48, 64))),
        Err(WeightsError::TensorOutOfBounds { .. })
    ));
    assert_eq!(
        parse(&forged(|b| put_u64(b, entry(1) + 48, off0))),
        Err(WeightsError::OverlappingTensors {
            first: name("trunk.0.weight"),
            second: name("trunk.0.bias")
        })
    );
}

#[test]
fn non_zero_padding() {
    // trunk.0.weight is 5 × 7 × 4 = 140 bytes: the 52 bytes after it up to the next 64 are padding.
    let off0 = get_u64(&bytes(), entry(0) + 48) as usize;
    assert_eq!(
        parse(&forged(|b| b[off0 + 150] = 7)),
        Err(WeightsError::NonZeroPadding {
            offset: off0 as u64 + 150
        })
    );
}

#[test]
fn nan_and_infinite_values() {
    let off = get_u64(&bytes(), entry(2) + 48) as usize;
    let b = forged(|b| b[off + 8..off + 12].copy_from_slice(&f32::NAN.to_le_bytes()));
    assert_eq!(
        parse(&b),
        Err(WeightsError::NonFiniteValue {
            name: name("trunk.1.weight"),
            index: 2
        })
    );
    let b = forged(|b| b[off..off + 4].copy_from_slice(&f32::NEG_INFINITY.to_le_bytes()));
    assert_eq!(
        parse(&b),
        Err(WeightsError::NonFiniteValue {
            name: name("trunk.1.weight"),
            index: 0
        })
    );
}

#[test]
fn the_writer_refuses_what_the_reader_would() {
    let mut f = file();
    f.tensors.pop();
    assert_eq!(
        f.to_bytes(),
        Err(WeightsError::MissingTensor {
            name: name("attn.out.bias")
        })
    );
    let mut f = file();
    let extra = f.tensors[0].clone();
    f.tensors.push(extra);
    assert_eq!(
        f.to_bytes(),
        Err(WeightsError::UnknownTensor {
            name: name("trunk.0.weight")
        })
    );
    let mut f = file();
    f.tensors[4].data[0] = f32::INFINITY;
    assert!(matches!(
        f.to_bytes(),
        Err(WeightsError::NonFiniteValue { .. })
    ));
    let mut f = file();
    f.tensors[0].data.pop();
    assert!(matches!(
        f.to_bytes(),
        Err(WeightsError::ShapeMismatch { .. })
    ));
    let mut f = file();
    f.header.heads = 3;
    assert!(matches!(
        f.to_bytes(),
        Err(WeightsError::BadHeader {
            field: HeaderField::Heads,
            ..
        })
    ));
}

#[test]
fn every_error_names_its_problem() {
    let msg = WeightsError::ShapeMismatch {
        name: name("head.bias"),
        expected: [2, 0],
        found: [3, 0],
    }
    .to_string();
    assert_eq!(
        msg,
        "tensor head.bias has shape [3], the header implies [2]"
    );
    assert!(WeightsError::ChecksumMismatch {
        stored: 1,
        computed: 2
    }
    .to_string()
    .contains("corrupted"));
    assert!(WeightsError::BadHeader {
        field: HeaderField::Hidden(2),
        value: 0
    }
    .to_string()
    .contains("hidden[2]"));
}

fn runner(cases: u32) -> TestRunner {
    let config = Config {
        cases,
        failure_persistence: None,
        ..Config::default()
    };
    TestRunner::new_with_rng(config, TestRng::deterministic_rng(RngAlgorithm::ChaCha))
}

#[test]
fn random_truncations_are_refused() {
    let b = bytes();
    let n = b.len();
    runner(2000)
        .run(&(0..n), |cut| {
            prop_assert!(parse(&b[..cut]).is_err());
            Ok(())
        })
        .unwrap();
}

#[test]
fn random_byte_flips_are_refused() {
    let b = bytes();
    let n = b.len();
    let flips = prop::collection::vec((0..n, 1u8..=255), 1..6);
    runner(4000)
        .run(&flips, |flips| {
            let mut c = b.clone();
            for (at, mask) in flips {
                c[at] ^= mask;
            }
            prop_assume!(c != b);
            prop_assert!(parse(&c).is_err(), "accepted a corrupted file");
            Ok(())
        })
        .unwrap();
}

#[test]
fn resealed_byte_flips_never_panic_and_what_is_accepted_is_consistent() {
    // As if a buggy writer had computed a correct checksum over wrong contents: the structural
    // checks alone must hold.
    let b = bytes();
    let n = b.len() - CHECKSUM_SIZE;
    let flips = prop::collection::vec((0..n, 1u8..=255), 1..4);
    runner(4000)
        .run(&flips, |flips| {
            let mut c = b.clone();
            for (at, mask) in flips {
                c[at] ^= mask;
            }
            seal(&mut c);
            if let Ok(f) = parse(&c) {
                // Only a change to finite data (parameters, action limits) can be accepted: the
                // structure is the original's.
                let structure = Header {
                    action_low: f.header.action_low,
                    action_high: f.header.action_high,
                    ..header()
                };
                prop_assert_eq!(f.header, structure);
                let again = WeightFile::parse(&f.to_bytes().unwrap(), &expect()).unwrap();
                prop_assert_eq!(again, f);
            }
            Ok(())
        })
        .unwrap();
}
