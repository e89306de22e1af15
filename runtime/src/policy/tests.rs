use super::*;
use crate::obs::{build, validate_frame};
use crate::synthetic;

fn max_err(policy: &mut Policy, file: &WeightFile, batch: &[Observation]) -> f64 {
    let mut actions = [Action::default(); MAX_CAVS];
    policy.forward(batch, &mut actions).unwrap();
    let mut worst = 0.0f64;
    for (o, a) in batch.iter().zip(&actions) {
        let r = reference_forward(file, o);
        worst = worst
            .max((f64::from(a.accel) - r[0]).abs())
            .max((f64::from(a.steer_rate) - r[1]).abs());
    }
    worst
}

#[test]
fn forward_matches_the_reference_on_thousands_of_inputs() {
    let mut rng = Rng::new(2024);
    let archs = [
        Architecture::default(),
        Architecture {
            hidden: vec![64, 48, 40],
            d_model: 32,
            heads: 4,
            ..Architecture::default()
        },
        Architecture {
            hidden: vec![37],
            d_model: 12,
            heads: 3,
            ..Architecture::default()
        },
        Architecture {
            hidden: vec![128, 128],
            d_model: 0,
            heads: 0,
            ..Architecture::default()
        },
    ];
    let mut checked = 0;
    for (ai, arch) in archs.iter().enumerate() {
        for role in Role::ALL {
            let file = random_weights(role, 11 + ai as u64, arch);
            for kernel in Kernel::supported() {
                let mut p = Policy::with_kernel(&file, kernel).unwrap();
                assert_eq!(p.kernel(), kernel);
                let cases = if ai == 0 { 120 } else { 40 };
                for _ in 0..cases {
                    let n = 1 + rng.below(MAX_CAVS as u64) as usize;
                    let batch: Vec<Observation> = (0..n)
                        .map(|_| {
                            // Include fully padded (no vehicles, no pedestrians) token sets.
                            let v = rng.below(K_VEH as u64 + 1) as usize;
                            let q = rng.below(P_PED as u64 + 1) as usize;
                            synthetic::random_observation(&mut rng, v, q)
                        })
                        .collect();
                    let err = max_err(&mut p, &file, &batch);
                    assert!(
                        err <= 1e-5,
                        "arch {ai} {role} {kernel:?}: max abs error {err}"
                    );
                    checked += n;
                }
            }
        }
    }
    assert!(checked >= 3000, "checked {checked} inputs");
}

#[test]
fn forward_matches_the_reference_on_built_observations_including_empty_token_sets() {
    let map = synthetic::cross_map();
    let file = random_weights(Role::Straight, 5, &Architecture::default());
    let mut p = Policy::new(&file).unwrap();
    for seed in 0..300u64 {
        // Frames from only the CAVs (empty token sets) up to full frames.
        let objects = [3usize, 8, 40, 64][seed as usize % 4];
        let f = synthetic::busy_frame(seed, 3, objects, &map);
        let valid = validate_frame(&f).unwrap();
        let mut batch = [Observation::ZERO; 3];
        for (c, o) in batch.iter_mut().enumerate() {
            build(&valid, c, &map, o).unwrap();
        }
        let err = max_err(&mut p, &file, &batch);
        assert!(err <= 1e-5, "seed {seed}: {err}");
    }
    // A lone CAV with no other road user at all: only the ego token is present.
    let f = synthetic::busy_frame(1, 1, 1, &map);
    let mut o = Observation::ZERO;
    build(&validate_frame(&f).unwrap(), 0, &map, &mut o).unwrap();
    assert_eq!(o.mask().iter().filter(|&&m| m).count(), 1);
    assert!(max_err(&mut p, &file, &[o]) <= 1e-5);
}

#[test]
fn batched_equals_one_at_a_time() {
    let mut rng = Rng::new(9);
    let file = random_weights(Role::Left, 3, &Architecture::default());
    let mut p = Policy::new(&file).unwrap();
    let batch: Vec<Observation> = (0..MAX_CAVS)
        .map(|i| synthetic::random_observation(&mut rng, i, i % 5))
        .collect();
    let mut together = [Action::default(); MAX_CAVS];
    p.forward(&batch, &mut together).unwrap();
    for (o, t) in batch.iter().zip(&together) {
        let mut single = [Action::default()];
        p.forward(core::slice::from_ref(o), &mut single).unwrap();
        assert!(
            (single[0].accel - t.accel).abs() < 1e-6
                && (single[0].steer_rate - t.steer_rate).abs() < 1e-6
        );
    }
}

#[test]
fn zero_output_projection_leaves_the_mlp_policy_unchanged() {
    let mut rng = Rng::new(77);
    let with = random_weights(Role::Right, 8, &Architecture::default());
    let mut zeroed = with.clone();
    for name in ["attn.out.weight", "attn.out.bias"] {
        zeroed.tensor_mut(name).unwrap().data.fill(0.0);
    }
    // The same trunk and head with no attention branch at all.
    let mut mlp = WeightFile::zeros(
        Architecture {
            d_model: 0,
            heads: 0,
            ..Architecture::default()
        }
        .header(Role::Right),
    );
    for t in &mut mlp.tensors {
        t.data
            .clone_from(&with.tensor(t.name.as_str()).unwrap().data);
    }
    let (mut a, mut b, mut c) = (
        Policy::new(&zeroed).unwrap(),
        Policy::new(&mlp).unwrap(),
        Policy::new(&with).unwrap(),
    );
    let batch: Vec<Observation> = (0..4)
        .map(|i| synthetic::random_observation(&mut rng, 2 * i, i))
        .collect();
    let (mut xa, mut xb, mut xc) = (
        [Action::default(); 4],
        [Action::default(); 4],
        [Action::default(); 4],
    );
    a.forward(&batch, &mut xa).unwrap();
    b.forward(&batch, &mut xb).unwrap();
    c.forward(&batch, &mut xc).unwrap();
    assert_eq!(xa, xb);
    assert_ne!(xa, xc, "a non-zero branch does change the actions");
    // The zero branch is skipped, and the result still equals the reference, which runs it.
    assert!(!a.runs_attention() && !b.runs_attention() && c.runs_attention());
    assert!(max_err(&mut a, &zeroed, &batch) <= 1e-5);
    // Only an all-zero projection is skipped: one non-zero bias entry brings the branch back.
    let mut one = zeroed.clone();
    one.tensor_mut("attn.out.bias").unwrap().data[5] = 0.25;
    let mut d = Policy::new(&one).unwrap();
    assert!(d.runs_attention());
    assert!(max_err(&mut d, &one, &batch) <= 1e-5);
}

#[test]
fn actions_stay_within_the_limits() {
    let mut rng = Rng::new(4);
    let arch = Architecture {
        action_low: [-8.0, -0.3],
        action_high: [2.0, 0.5],
        ..Architecture::default()
    };
    let file = random_weights(Role::Left, 1, &arch);
    let mut p = Policy::new(&file).unwrap();
    for _ in 0..200 {
        let mut o = synthetic::random_observation(&mut rng, 8, 4);
        for v in o.values.iter_mut() {
            *v *= 3.0; // push the pre-activations far out
        }
        let mut a = [Action::default()];
        p.forward(&[o], &mut a).unwrap();
        assert!((-8.0..=2.0).contains(&a[0].accel) && (-0.3..=0.5).contains(&a[0].steer_rate));
    }
}

#[test]
fn misuse_and_bad_files_give_errors() {
    let file = random_weights(Role::Left, 1, &Architecture::default());
    let mut p = Policy::new(&file).unwrap();
    let obs = [Observation::ZERO; MAX_CAVS + 1];
    let mut actions = [Action::default(); MAX_CAVS + 1];
    assert_eq!(
        p.forward(&obs, &mut actions),
        Err(PolicyError::BatchTooLarge {
            batch: MAX_CAVS + 1
        })
    );
    assert_eq!(
        p.forward(&obs[..3], &mut actions[..2]),
        Err(PolicyError::OutputTooShort { batch: 3, room: 2 })
    );
    assert_eq!(p.forward(&[], &mut []), Ok(()));
    let wide = Architecture {
        hidden: vec![MAX_HIDDEN_WIDTH + 1],
        ..Architecture::default()
    };
    let e = Policy::new(&random_weights(Role::Left, 1, &wide)).unwrap_err();
    assert!(
        matches!(
            e,
            PolicyError::Weights(WeightsError::CapacityExceeded { .. })
        ),
        "{e}"
    );
    let mut other = random_weights(Role::Left, 1, &Architecture::default());
    other.header.layout_hash ^= 1;
    let e = Policy::new(&other).unwrap_err();
    assert!(
        matches!(
            e,
            PolicyError::Weights(WeightsError::LayoutHashMismatch { .. })
        ),
        "{e}"
    );
    assert!(e.to_string().contains("trained on another layout"), "{e}");
    // A file of layout v1 is named as such, with what to do.
    let mut v1 = random_weights(Role::Left, 1, &Architecture::default());
    v1.header.layout_hash = crate::obs::LAYOUT_HASH_V1;
    let e = Policy::new(&v1).unwrap_err().to_string();
    assert!(
        e.contains("layout v1 (hash 6cfd3165c26893ff)")
            && e.contains(&format!("builds v{}", crate::obs::LAYOUT_VERSION))
            && e.contains("retrain"),
        "{e}"
    );
    let mut nan = random_weights(Role::Left, 1, &Architecture::default());
    nan.tensors[2].data[5] = f32::NAN;
    assert!(matches!(
        Policy::new(&nan),
        Err(PolicyError::Weights(WeightsError::NonFiniteValue { .. }))
    ));
}

#[test]
fn random_weights_are_seeded() {
    let a = random_weights(Role::Left, 1, &Architecture::default());
    assert_eq!(a, random_weights(Role::Left, 1, &Architecture::default()));
    assert_ne!(a, random_weights(Role::Left, 2, &Architecture::default()));
    assert_ne!(
        a.tensors[0].data,
        random_weights(Role::Right, 1, &Architecture::default()).tensors[0].data
    );
}

#[test]
fn constant_weights_give_their_action_whatever_the_input() {
    let arch = Architecture::default();
    let file = constant_weights(Role::Straight, &arch, 0.0, 0.0).unwrap();
    let mut p = Policy::new(&file).unwrap();
    let mut rng = Rng::new(5);
    let obs: Vec<Observation> = (0..4)
        .map(|i| synthetic::random_observation(&mut rng, i * 2, i))
        .collect();
    let mut a = [Action::default(); 4];
    p.forward(&obs, &mut a).unwrap();
    for x in a {
        assert!(x.accel.abs() < 1e-5 && x.steer_rate.abs() < 1e-6, "{x:?}");
    }
    let f = constant_weights(Role::Left, &arch, -1.5, 0.2).unwrap();
    Policy::new(&f)
        .unwrap()
        .forward(&obs[..1], &mut a[..1])
        .unwrap();
    assert!((a[0].accel + 1.5).abs() < 1e-5 && (a[0].steer_rate - 0.2).abs() < 1e-5);
    assert!(
        constant_weights(Role::Left, &arch, 3.0, 0.0).is_none(),
        "at the limit"
    );
    assert!(constant_weights(Role::Left, &arch, f32::NAN, 0.0).is_none());
}

#[test]
fn from_files_loads_three_roles_in_order_and_names_a_misplaced_one() {
    let arch = Architecture::default();
    let [l, s, r] = Role::ALL.map(|role| random_weights(role, 2, &arch));
    let ok = from_files(&[l.clone(), s.clone(), r.clone()]).unwrap();
    assert_eq!(ok.map(|p| p.role()), Role::ALL);
    match from_files(&[s, l, r]) {
        Err(LoadError::Policy {
            role: Role::Left,
            error:
                PolicyError::RoleMismatch {
                    expected: Role::Left,
                    found: Role::Straight,
                },
        }) => {}
        other => panic!(
            "expected a role mismatch for the left slot, got {:?}",
            other.err()
        ),
    }
}
