//! Offline inter-chunk error analysis: literal numbers on hand-made pairs, the committed
//! plan as the policy-side methods see it, and determinism.
#![allow(clippy::unwrap_used)]

use seam_policy::analysis::{
    analyze_pairs, analyze_reference, reference_layout, reference_pairs, ChunkPair,
    ErrorAccumulator, GroupSpan, PairError, PairLayout, ReferenceOptions,
};
use seam_policy::{ModelConfig, ReferencePolicy};

/// H = 5, 3 DoF, s = 1, d_est = 2: overlap steps 1..4, delay region 1..2, remaining 3..4.
fn small_layout() -> PairLayout {
    PairLayout {
        h: 5,
        dof: 3,
        s: 1,
        d_est: 2,
        groups: vec![
            GroupSpan {
                name: "arm".into(),
                start: 0,
                len: 1,
            },
            GroupSpan {
                name: "gripper".into(),
                start: 1,
                len: 1,
            },
            // A second span of "arm": components merge by name.
            GroupSpan {
                name: "arm".into(),
                start: 2,
                len: 1,
            },
        ],
    }
}

/// Frame-major 5 × 3 chunks. b's frame i is compared with a's frame i + 1.
fn small_pair() -> ChunkPair {
    #[rustfmt::skip]
    let a = vec![
        9.0, 9.0, 9.0, // frame 0: never compared (executed before b's observation)
        1.0, 0.5, 2.0, // frame 1 ↔ b frame 0 (step 1)
        1.0, 0.5, 2.0, // frame 2 ↔ b frame 1 (step 2)
        1.0, 0.5, 2.0, // frame 3 ↔ b frame 2 (step 3)
        1.0, 0.5, 2.0, // frame 4 ↔ b frame 3 (step 4)
    ];
    #[rustfmt::skip]
    let b = vec![
        1.0, 0.5, 2.0,   // step 1: no difference
        1.1, 0.5, 1.7,   // step 2: arm |0.1|, |0.3|; gripper 0
        0.0, 0.75, 2.0,  // step 3: arm |1.0|, 0; gripper 0.25
        1.5, 0.0, 2.5,   // step 4: arm 0.5, 0.5; gripper 0.5
        7.0, 7.0, 7.0,   // frame 4: beyond the overlap, never compared
    ];
    ChunkPair {
        method: "hand".into(),
        layout: small_layout(),
        a,
        b,
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-12
}

#[test]
fn hand_made_pair_gives_the_literal_errors() {
    let an = analyze_pairs(&[small_pair()]).unwrap();
    assert_eq!(an.components, ["arm", "gripper"]);
    assert_eq!(an.overlap(), 4);
    let arm = an.get("hand", "arm").unwrap();
    assert_eq!(arm.dof, 2);
    let want_mae = [0.0, 0.2, 0.5, 0.5];
    let want_max = [0.0, 0.3, 1.0, 0.5];
    for i in 0..4 {
        assert!(
            close(arm.mae[i], want_mae[i]),
            "step {}: {}",
            i + 1,
            arm.mae[i]
        );
        assert!(
            close(arm.max[i], want_max[i]),
            "step {}: {}",
            i + 1,
            arm.max[i]
        );
        assert!(close(arm.worst[i], want_max[i]));
    }
    // Δ_delay = mean over steps 1..2, Δ_rem over 3..4.
    assert!(close(arm.delay_mae, 0.1));
    assert!(close(arm.rem_mae, 0.5));
    assert!(close(arm.delay_max, 0.15));
    assert!(close(arm.rem_max, 0.75));
    assert!(close(arm.delay_worst, 0.3));
    let g = an.get("hand", "gripper").unwrap();
    assert_eq!(g.mae, vec![0.0, 0.0, 0.25, 0.5]);
    assert!(close(g.delay_mae, 0.0));
    assert!(close(g.rem_mae, 0.375));
}

#[test]
fn pairs_are_averaged_per_method_and_worst_is_the_maximum() {
    let p1 = small_pair();
    let mut p2 = small_pair();
    // Second pair: identical chunks over the overlap → zero error.
    p2.b[..12].copy_from_slice(&p2.a[3..15]);
    let mut other = small_pair();
    other.method = "other".into();
    let an = analyze_pairs(&[p1, p2, other]).unwrap();
    assert_eq!(an.methods.len(), 2);
    assert_eq!(an.methods[0].method, "hand");
    assert_eq!(an.methods[0].pairs, 2);
    assert_eq!(an.methods[1].pairs, 1);
    let arm = an.get("hand", "arm").unwrap();
    assert!(close(arm.mae[2], 0.25));
    assert!(close(arm.max[2], 0.5));
    assert!(close(arm.worst[2], 1.0));
    assert!(close(an.get("other", "arm").unwrap().mae[2], 0.5));
}

#[test]
fn malformed_pairs_are_refused_with_the_reason() {
    let mut short = small_pair();
    short.b.pop();
    assert_eq!(
        analyze_pairs(&[small_pair(), short]).unwrap_err(),
        (
            Some(1),
            PairError::Length {
                side: seam_policy::analysis::Side::B,
                got: 14,
                want: 15
            }
        )
    );
    let mut other = small_pair();
    other.layout.d_est = 1;
    assert_eq!(
        analyze_pairs(&[small_pair(), other]).unwrap_err(),
        (Some(1), PairError::LayoutMismatch)
    );
    assert_eq!(analyze_pairs(&[]).unwrap_err(), (None, PairError::Empty));
    let mut bad = small_layout();
    bad.groups[1].start = 3;
    assert_eq!(
        ErrorAccumulator::new(bad).unwrap_err(),
        PairError::Group { index: 1 }
    );
    let mut bad = small_layout();
    bad.d_est = 0;
    assert!(ErrorAccumulator::new(bad).is_err());
    let msg = PairError::DelayRegion {
        d_est: 0,
        overlap: 4,
    }
    .to_string();
    assert!(msg.contains("d_est = 0"), "{msg}");
}

fn policy() -> ReferencePolicy {
    ReferencePolicy::new(ModelConfig::default_robot(), 10).unwrap()
}

#[test]
fn reference_pairs_carry_the_committed_plan() {
    let p = policy();
    let opts = ReferenceOptions::new(3, 7, 4, 8);
    let mut pairs = Vec::new();
    reference_pairs(&p, &opts, |pair| pairs.push(pair)).unwrap();
    assert_eq!(pairs.len(), 12);
    let labels: Vec<&str> = pairs[..4].iter().map(|p| p.method.as_str()).collect();
    assert_eq!(labels, ["async", "simple", "infer", "train"]);
    let dof = 20;
    for (k, pair) in pairs.iter().enumerate() {
        pair.validate().unwrap();
        // Every method of one pair sees the same chunk A.
        assert_eq!(pair.a, pairs[k - k % 4].a);
        // Values are what the link carries: f32.
        assert!(pair.b.iter().all(|v| f64::from(*v as f32) == *v));
        let committed = &pair.a[4 * dof..];
        let delay = 8 * dof;
        match pair.method.as_str() {
            // train: the delay region is the committed plan, bit for bit.
            "train" => assert_eq!(&pair.b[..delay], &committed[..delay]),
            // simple: weight 1 in the delay region pins it to the plan.
            "simple" => {
                for (x, y) in pair.b[..delay].iter().zip(committed) {
                    assert!((x - y).abs() <= 1e-6, "{x} vs {y}");
                }
            }
            _ => {}
        }
    }
    // Consecutive pairs follow one trajectory: B's observation is A's frame s, which is
    // where the next A starts (its frame 0 is drawn around that state).
    let next_a0 = &pairs[4].a[..dof];
    let prev_s = &pairs[0].a[4 * dof..5 * dof];
    // Relative to each DoF's range (radians for the joints, percent for the grippers).
    let gap = next_a0
        .iter()
        .zip(prev_s)
        .zip(p.config().ranges())
        .map(|((x, y), (lo, hi))| (x - y).abs() / (hi - lo))
        .fold(0.0, f64::max);
    assert!(
        gap < 0.02,
        "frame 0 drifted {gap} of its range from the observed state"
    );
}

#[test]
fn reference_analysis_shows_the_methods_effect() {
    let p = policy();
    let an = analyze_reference(&p, &ReferenceOptions::new(12, 3, 4, 8)).unwrap();
    assert_eq!(an.components, ["arm", "torso", "head", "gripper"]);
    assert_eq!(an.overlap(), 20);
    for comp in ["arm", "torso", "head", "gripper"] {
        let none = an.get("async", comp).unwrap();
        let train = an.get("train", comp).unwrap();
        let simple = an.get("simple", comp).unwrap();
        let infer = an.get("infer", comp).unwrap();
        // Exactly zero for train over the whole delay region, in every pair.
        assert_eq!(train.delay_worst, 0.0, "{comp}");
        assert!(simple.delay_worst <= 1e-6, "{comp}: {}", simple.delay_worst);
        assert!(none.delay_mae > 0.0, "{comp}");
        // infer is guidance, not a constraint: its delay region is not pinned.
        assert!(infer.delay_worst > 1e-6, "{comp}");
        // Beyond the delay region nothing pins B to A.
        assert!(train.rem_mae > 0.0 && none.rem_mae > 0.0, "{comp}");
        assert_eq!(none.mae.len(), 20);
    }
    // infer pulls toward the plan, but weakly on this model: its data spread (σ ≤ 0.05
    // units) is far below the unit noise scale, so ∂x̂₁/∂x_τ is small and β caps r(τ).
    let delay_mae = |method: &str| an.get(method, "arm").unwrap().delay_mae;
    let (none, infer) = (delay_mae("async"), delay_mae("infer"));
    assert!(infer < 0.95 * none, "infer {infer} async {none}");
}

#[test]
fn reference_analysis_is_deterministic_per_seed() {
    let p = policy();
    let a = analyze_reference(&p, &ReferenceOptions::new(4, 11, 4, 8)).unwrap();
    let b = analyze_reference(&p, &ReferenceOptions::new(4, 11, 4, 8)).unwrap();
    let c = analyze_reference(&p, &ReferenceOptions::new(4, 12, 4, 8)).unwrap();
    let bits = |an: &seam_policy::analysis::Analysis| -> Vec<u64> {
        an.methods
            .iter()
            .flat_map(|m| m.components.iter())
            .flat_map(|c| c.mae.iter().chain(&c.max).chain(&c.worst))
            .map(|x| x.to_bits())
            .collect()
    };
    assert_eq!(bits(&a), bits(&b));
    assert_ne!(bits(&a), bits(&c));
}

#[test]
fn unusable_horizons_are_refused() {
    let p = policy();
    let err = analyze_reference(&p, &ReferenceOptions::new(1, 1, 4, 20)).unwrap_err();
    assert!(err.to_string().contains("d_est = 20"), "{err}");
    let l = reference_layout(p.config(), 24, 8);
    assert_eq!(l.validate(), Err(PairError::Horizon { h: 24, s: 24 }));
}
