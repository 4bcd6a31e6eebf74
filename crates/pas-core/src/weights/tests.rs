//! Tests of the weights document: round trips, checksums, versions, bounds, refusals.
use super::*;

fn trained(variant: NnVariant, bias: bool) -> Compensator {
    let cfg = NnConfig {
        variant,
        bias,
        hidden: 9,
        ..NnConfig::default()
    };
    let mut c = Compensator::new(&cfg, 11);
    for k in 0..20 {
        let r = [0.05 * k as f64, 1.0 - 0.04 * k as f64];
        c.learn(r, [0.3, 0.6], [0.1, -0.05], [true, true]);
    }
    c.stats_mut().elapsed_s = 12.5;
    c.stats_mut().last_sse = [0.25, 0.125];
    c
}

fn text() -> String {
    WeightsFile::from_compensator(&trained(NnVariant::Two, true), &Workspace::default())
        .to_json_string()
}

#[test]
fn round_trip_all_variants() {
    for variant in [NnVariant::Two, NnVariant::One] {
        for bias in [false, true] {
            let c = trained(variant, bias);
            let ws = Workspace {
                min_um: [1.0, 2.0],
                max_um: [17.0, 19.5],
            };
            let text = WeightsFile::from_compensator(&c, &ws).to_json_string();
            let file = WeightsFile::parse(&text).unwrap();
            assert_eq!(file.workspace(), &ws);
            let back = file.into_compensator().unwrap();
            assert_eq!(back.config(), c.config());
            assert_eq!(back.nets(), c.nets());
            assert!(back.is_trained());
            assert_eq!(back.stats(), c.stats());
        }
    }
}

#[test]
fn truncated_files_are_refused() {
    let t = text();
    for cut in [0, 1, t.len() / 3, t.len() / 2, t.len() - 2] {
        let e = WeightsFile::parse(&t[..cut]).unwrap_err();
        assert!(matches!(e, WeightsError::Json(_)), "cut {cut}: {e}");
    }
}

#[test]
fn a_changed_weight_fails_the_checksum() {
    let mut v: serde_json::Value = serde_json::from_str(&text()).unwrap();
    let w = &mut v["nets"][1]["hidden"][3][1];
    *w = serde_json::json!(w.as_f64().unwrap() + 1e-9);
    let e = WeightsFile::from_value(v).unwrap_err();
    assert!(matches!(e, WeightsError::Checksum { .. }), "{e}");
}

#[test]
fn a_corrupted_byte_is_refused() {
    // Flip one digit inside the weights region of the text.
    let t = text();
    let at = t.find("\"output\"").unwrap() + 20;
    let mut bytes = t.into_bytes();
    let pos = (at..bytes.len())
        .find(|&i| bytes[i].is_ascii_digit())
        .unwrap();
    bytes[pos] = if bytes[pos] == b'7' { b'3' } else { b'7' };
    let e = WeightsFile::parse(std::str::from_utf8(&bytes).unwrap()).unwrap_err();
    assert!(matches!(e, WeightsError::Checksum { .. }), "{e}");
}

#[test]
fn a_changed_turning_source_fails_the_checksum() {
    let mut v: serde_json::Value = serde_json::from_str(&text()).unwrap();
    assert_eq!(v["turning"], "reference");
    v["turning"] = serde_json::json!("measured");
    assert!(matches!(
        WeightsFile::from_value(v).unwrap_err(),
        WeightsError::Checksum { .. }
    ));
}

#[test]
fn bad_checksum_is_refused() {
    let mut v: serde_json::Value = serde_json::from_str(&text()).unwrap();
    v["checksum"] = serde_json::json!("fnv1a64:0000000000000000");
    assert!(matches!(
        WeightsFile::from_value(v).unwrap_err(),
        WeightsError::Checksum { .. }
    ));
}

#[test]
fn wrong_shapes_are_refused() {
    let base: serde_json::Value = serde_json::from_str(&text()).unwrap();
    let mut cases = Vec::new();
    let mut v = base.clone();
    v["hidden"] = serde_json::json!(10);
    cases.push(v);
    let mut v = base.clone();
    v["nets"][0]["hidden"].as_array_mut().unwrap().pop();
    cases.push(v);
    let mut v = base.clone();
    v["nets"][0]["output"][0]
        .as_array_mut()
        .unwrap()
        .push(serde_json::json!(0.5));
    cases.push(v);
    let mut v = base.clone();
    v["nets"].as_array_mut().unwrap().pop();
    cases.push(v);
    let mut v = base.clone();
    v["bias"] = serde_json::json!(false);
    cases.push(v);
    let mut v = base.clone();
    v["variant"] = serde_json::json!("one");
    cases.push(v);
    let mut v = base.clone();
    v["hidden"] = serde_json::json!(MAX_HIDDEN + 1);
    cases.push(v);
    for (k, v) in cases.into_iter().enumerate() {
        let e = WeightsFile::from_value(v).unwrap_err();
        assert!(matches!(e, WeightsError::Shape(_)), "case {k}: {e}");
    }
}

#[test]
fn nn_parameters_outside_their_domain_are_refused_with_the_typed_error() {
    let mut v: serde_json::Value = serde_json::from_str(&text()).unwrap();
    v["learning_rate"] = serde_json::json!(0.0);
    assert_eq!(
        WeightsFile::from_value(v).unwrap_err(),
        WeightsError::Nn(NnConfigError::LearningRate(0.0))
    );
}

#[test]
fn non_finite_values_are_refused() {
    // JSON has no NaN literal; serde_json writes it as null, which is refused as a type
    // error, and a huge literal overflows to infinity on parse.
    let t = text();
    let at = t.find("\"hidden\": [").unwrap();
    let rest = &t[at..];
    let num_start = at + rest.find(|c: char| c == '-' || c.is_ascii_digit()).unwrap();
    let num_end = num_start + t[num_start..].find([',', '\n', ']']).unwrap();
    // Each edit is refused by the JSON layer, each for its own reason.
    for (bad, why) in [
        ("null", "invalid type: null, expected f64"),
        ("NaN", "expected value"),
        ("1e999", "number out of range"),
    ] {
        let edited = format!("{}{}{}", &t[..num_start], bad, &t[num_end..]);
        match WeightsFile::parse(&edited).unwrap_err() {
            WeightsError::Json(msg) => assert!(msg.contains(why), "{bad}: {msg}"),
            e => panic!("{bad}: expected a JSON error, got {e}"),
        }
    }
    // A file built in code with a NaN (not through JSON) is refused by name.
    let mut f = WeightsFile::parse(&t).unwrap();
    f.nets[0].output[0][2] = f64::NAN;
    assert!(matches!(
        f.validate().unwrap_err(),
        WeightsError::NonFinite(_)
    ));
    assert!(f.into_compensator().is_err());
}

#[test]
fn other_formats_versions_and_ranges_are_refused() {
    let base: serde_json::Value = serde_json::from_str(&text()).unwrap();
    let mut v = base.clone();
    v["format"] = serde_json::json!("something-else");
    assert!(matches!(
        WeightsFile::from_value(v).unwrap_err(),
        WeightsError::Format(_)
    ));
    let mut v = base.clone();
    v["version"] = serde_json::json!(VERSION + 1);
    assert_eq!(
        WeightsFile::from_value(v).unwrap_err(),
        WeightsError::Version(u64::from(VERSION + 1))
    );
    let mut v = base.clone();
    v["version"] = serde_json::json!(0);
    assert_eq!(
        WeightsFile::from_value(v).unwrap_err(),
        WeightsError::Version(0)
    );
    let mut v = base.clone();
    v["normalization"]["max_um"][1] = serde_json::json!(0.1);
    assert!(matches!(
        WeightsFile::from_value(v).unwrap_err(),
        WeightsError::Normalization(_)
    ));
    let mut v = base.clone();
    v["extra"] = serde_json::json!(1);
    assert!(matches!(
        WeightsFile::from_value(v).unwrap_err(),
        WeightsError::Json(_)
    ));
    assert!(matches!(
        WeightsFile::parse("[1,2]").unwrap_err(),
        WeightsError::Json(_)
    ));
}

/// Decodes `v` without validating, applies `edit`, and re-signs it with a correct
/// checksum: what a careless (or malicious) tool that knows the checksum would write.
fn resigned(v: &serde_json::Value, edit: impl FnOnce(&mut WeightsFile)) -> serde_json::Value {
    let mut f: WeightsFile = serde_json::from_value(v.clone()).unwrap();
    edit(&mut f);
    f.checksum = f.compute_checksum();
    serde_json::to_value(&f).unwrap()
}

#[test]
fn this_build_writes_the_current_version() {
    let v: serde_json::Value = serde_json::from_str(&text()).unwrap();
    assert_eq!(v["version"], serde_json::json!(VERSION));
    assert_eq!(VERSION, 5);
    // No learned correction and no hysteresis model: no such keys at all.
    assert!(v.get("learned").is_none());
    assert!(v.get("hysteresis").is_none());
}

/// `learning_rate`, `trained` and the training statistics are inside the checksum.
#[test]
fn the_checksum_covers_every_field() {
    let base: serde_json::Value = serde_json::from_str(&text()).unwrap();
    type Edit = fn(&mut serde_json::Value);
    let edits: [(&str, Edit); 7] = [
        ("learning_rate", |v| {
            v["learning_rate"] = serde_json::json!(0.61)
        }),
        ("trained", |v| v["trained"] = serde_json::json!(false)),
        ("training.updates", |v| {
            v["training"]["updates"][0] = serde_json::json!(21)
        }),
        ("training.elapsed_s", |v| {
            v["training"]["elapsed_s"] = serde_json::json!(13.0)
        }),
        ("training.last_sse", |v| {
            v["training"]["last_sse"][1] = serde_json::json!(0.5)
        }),
        ("reversal_blend_n", |v| {
            v["reversal_blend_n"] = serde_json::json!(0.031)
        }),
        ("normalization", |v| {
            v["normalization"]["min_um"][0] = serde_json::json!(0.25)
        }),
    ];
    for (what, edit) in edits {
        let mut v = base.clone();
        edit(&mut v);
        assert_ne!(v, base, "{what}: the edit must change the document");
        match WeightsFile::from_value(v).unwrap_err() {
            WeightsError::Checksum { .. } => {}
            e => panic!("{what}: expected a checksum mismatch, got {e}"),
        }
    }
}

/// Files written by the previous build (version 1, whose checksum did not cover
/// `learning_rate`, `trained` and `training`) still load, and are still verified.
#[test]
fn version_1_files_still_load_and_verify() {
    for text in [
        include_str!("../../tests/data/weights-v1-two.json"),
        include_str!("../../tests/data/weights-v1-one.json"),
    ] {
        let file = WeightsFile::parse(text).unwrap();
        assert_eq!(file.version, 1);
        let comp = file.clone().into_compensator().unwrap();
        assert!(comp.is_trained());
        assert_eq!(comp.stats().elapsed_s, 12.5);
        assert_eq!(comp.stats().updates, [20, 20]);
        // Written again, it is a file of this build's version describing the same compensator.
        let again = WeightsFile::from_compensator(&comp, file.workspace());
        assert_eq!(again.version, VERSION);
        assert_eq!(again.nets, file.nets);
        let back = WeightsFile::parse(&again.to_json_string()).unwrap();
        assert_eq!(back.into_compensator().unwrap(), comp);
        // A changed weight still fails the version 1 checksum.
        let mut v: serde_json::Value = serde_json::from_str(text).unwrap();
        let w = &mut v["nets"][0]["output"][0][1];
        *w = serde_json::json!(w.as_f64().unwrap() + 1e-9);
        assert!(matches!(
            WeightsFile::from_value(v).unwrap_err(),
            WeightsError::Checksum { .. }
        ));
        // Relabelled as version 2 it does not verify (the version is inside both).
        let mut v: serde_json::Value = serde_json::from_str(text).unwrap();
        v["version"] = serde_json::json!(2);
        assert!(matches!(
            WeightsFile::from_value(v).unwrap_err(),
            WeightsError::Checksum { .. }
        ));
    }
}

/// A correctly checksummed file whose weights could not be a duty correction is refused,
/// whatever its version.
#[test]
fn weights_beyond_the_physical_bounds_are_refused() {
    let v2: serde_json::Value = serde_json::from_str(&text()).unwrap();
    let v1: serde_json::Value =
        serde_json::from_str(include_str!("../../tests/data/weights-v1-two.json")).unwrap();
    for base in [&v2, &v1] {
        type Edit = fn(&mut WeightsFile);
        let cases: [(&str, Edit); 5] = [
            ("output +1e308", |f| f.nets[0].output[0][2] = 1e308),
            ("output -1e308", |f| f.nets[1].output[0][0] = -1e308),
            ("hidden 1e308", |f| f.nets[1].hidden[1][0] = 1e308),
            ("hidden -2e4", |f| {
                f.nets[0].hidden[0][2] = -2.0 * MAX_HIDDEN_WEIGHT
            }),
            ("negative elapsed", |f| f.training.elapsed_s = -1.0),
        ];
        for (what, edit) in cases {
            let v = resigned(base, edit);
            match WeightsFile::from_value(v).unwrap_err() {
                WeightsError::OutOfBounds(msg) => assert!(!msg.is_empty()),
                e => panic!("{what}: expected out of bounds, got {e}"),
            }
        }
        // The output bound is on the worst case 0.1 · Σ|wL|: just within it is accepted,
        // just beyond it is not.
        let hidden = base["hidden"].as_u64().unwrap() as usize;
        let at = 0.99 * MAX_OUTPUT_SPAN_DUTY / OUTPUT_GAIN / hidden as f64;
        let ok = resigned(base, |f| {
            f.nets[0].output[0] = (0..hidden)
                .map(|j| if j % 2 == 0 { at } else { -at })
                .collect()
        });
        let comp = WeightsFile::from_value(ok)
            .unwrap()
            .into_compensator()
            .unwrap();
        assert!(comp.nets()[0].output_weight(0, 0) == at);
        let over = resigned(base, |f| {
            f.nets[0].output[0] = vec![1.02 * at; hidden];
        });
        assert!(matches!(
            WeightsFile::from_value(over).unwrap_err(),
            WeightsError::OutOfBounds(_)
        ));
        // Hidden weights right at the bound are accepted.
        let ok = resigned(base, |f| f.nets[0].hidden[0][0] = -MAX_HIDDEN_WEIGHT);
        assert!(WeightsFile::from_value(ok).is_ok());
    }
}

/// A file written by the version 2 build (a short training on the default daemon, saved
/// with `pas-cli save`) still loads and verifies, and relabelled as version 3 it does not.
#[test]
fn version_2_files_still_load_and_verify() {
    let text = include_str!("../../tests/data/weights-v2-two.json");
    let file = WeightsFile::parse(text).unwrap();
    assert_eq!(file.version, 2);
    assert_eq!(file.learned().unwrap(), None);
    let comp = file.clone().into_compensator().unwrap();
    assert!(comp.is_trained());
    assert_eq!(comp.stats().updates, [606, 606]);
    let mut v: serde_json::Value = serde_json::from_str(text).unwrap();
    v["version"] = serde_json::json!(3);
    assert!(matches!(
        WeightsFile::from_value(v).unwrap_err(),
        WeightsError::Checksum { .. }
    ));
}

/// An edit of a weights document as JSON.
type Edit = fn(&mut serde_json::Value);

fn learned_circle() -> LearnedCorrection {
    let x: Vec<f64> = (0..200).map(|i| 0.01 * (i as f64 * 0.1).sin()).collect();
    let y: Vec<f64> = (0..200).map(|i| -0.02 * (i as f64 * 0.07).cos()).collect();
    LearnedCorrection {
        trajectory: crate::setpoint::Trajectory::Circle {
            radius_um: 7.5,
            freq_hz: 2.0,
            center_um: [9.25, 9.25],
            cycles: 1.0,
        },
        mode: crate::types::Mode::PiNn,
        periods: 20,
        correction: crate::ilc::Correction::from_values([&x, &y]).unwrap(),
        integral_duty: None,
    }
}

fn learned_value() -> serde_json::Value {
    let l = learned_circle();
    let f = WeightsFile::from_compensator(&trained(NnVariant::Two, true), &Workspace::default())
        .with_learned(Some(&l));
    serde_json::from_str(&f.to_json_string()).unwrap()
}

/// A learned correction goes into the file and comes back bit for bit.
#[test]
fn a_learned_correction_round_trips() {
    let l = learned_circle();
    let v = learned_value();
    assert_eq!(v["learned"]["mode"], "pi-nn");
    assert_eq!(v["learned"]["x"].as_array().unwrap().len(), 200);
    let file = WeightsFile::from_value(v).unwrap();
    assert_eq!(file.learned().unwrap(), Some(l));
    // Dropping it again leaves a file without one.
    let none = file.with_learned(None);
    assert!(WeightsFile::parse(&none.to_json_string())
        .unwrap()
        .learned()
        .unwrap()
        .is_none());
}

/// The learned integral is not saved (it fits the session it was learned in): a correction
/// with one comes back without.
#[test]
fn a_learned_correction_comes_back_without_its_integral() {
    let mut l = learned_circle();
    l.integral_duty = Some([0.002, -0.01]);
    let f = WeightsFile::from_compensator(&trained(NnVariant::Two, true), &Workspace::default())
        .with_learned(Some(&l));
    let text = f.to_json_string();
    assert!(!text.contains("integral"), "{text}");
    let back = WeightsFile::parse(&text)
        .unwrap()
        .learned()
        .unwrap()
        .unwrap();
    assert_eq!(back.integral_duty, None);
    assert_eq!(back.correction, l.correction);
}

/// The checksum covers the learned section: one changed value, the mode, the trajectory or
/// the periods is a mismatch.
#[test]
fn the_checksum_covers_the_learned_correction() {
    let edits: [(&str, Edit); 5] = [
        ("a value", |v| {
            v["learned"]["y"][17] = serde_json::json!(0.001)
        }),
        ("the mode", |v| {
            v["learned"]["mode"] = serde_json::json!("pi-lffc")
        }),
        ("the radius", |v| {
            v["learned"]["trajectory"]["radius_um"] = serde_json::json!(7.0)
        }),
        ("the periods", |v| {
            v["learned"]["periods"] = serde_json::json!(21)
        }),
        ("its removal", |v| {
            v.as_object_mut().unwrap().remove("learned");
        }),
    ];
    for (what, edit) in edits {
        let mut v = learned_value();
        edit(&mut v);
        match WeightsFile::from_value(v).unwrap_err() {
            WeightsError::Checksum { .. } => {}
            e => panic!("{what}: expected a checksum mismatch, got {e}"),
        }
    }
}

/// Learned sections that no learning could have written are refused, whatever the checksum.
#[test]
fn impossible_learned_corrections_are_refused() {
    let edits: [(&str, Edit); 5] = [
        ("bins differ", |v| {
            v["learned"]["y"].as_array_mut().unwrap().pop();
        }),
        ("no bins", |v| {
            v["learned"]["x"] = serde_json::json!([]);
            v["learned"]["y"] = serde_json::json!([]);
        }),
        ("beyond the duty range", |v| {
            v["learned"]["x"][3] = serde_json::json!(1.5)
        }),
        ("cycles not 1", |v| {
            v["learned"]["trajectory"]["cycles"] = serde_json::json!(5.0)
        }),
        ("in a version 2 file", |v| {
            v["version"] = serde_json::json!(2)
        }),
    ];
    for (what, edit) in edits {
        let mut v = learned_value();
        edit(&mut v);
        let mut f: WeightsFile = serde_json::from_value(v).unwrap();
        f.checksum = f.compute_checksum();
        let e = WeightsFile::from_value(serde_json::to_value(&f).unwrap()).unwrap_err();
        assert!(
            matches!(e, WeightsError::Shape(_) | WeightsError::OutOfBounds(_)),
            "{what}: {e}"
        );
    }
    // More bins than a table holds.
    let mut v = learned_value();
    let many = vec![serde_json::json!(0.0); crate::ilc::MAX_BINS + 1];
    v["learned"]["x"] = serde_json::Value::Array(many.clone());
    v["learned"]["y"] = serde_json::Value::Array(many);
    let mut f: WeightsFile = serde_json::from_value(v).unwrap();
    f.checksum = f.compute_checksum();
    assert!(matches!(
        WeightsFile::from_value(serde_json::to_value(&f).unwrap()).unwrap_err(),
        WeightsError::Shape(_)
    ));
}

/// A hysteresis model of X only (as `calibrate --hysteresis --axis x` leaves it).
fn hysteresis_model() -> crate::hysteresis::HysteresisModel {
    let cells = crate::hysteresis::cell_count(5);
    let w: Vec<f64> = (0..cells)
        .map(|c| if c % 4 == 0 { 0.0 } else { 3.0 + c as f64 })
        .collect();
    let m = crate::hysteresis::AxisModel::new(0.2, 0.15, 5, -1.25, 2.5, &w).unwrap();
    crate::hysteresis::HysteresisModel {
        axes: [Some(m), None],
        residual_um: [Some((0.125, 0.5)), None],
        swept_state: [None, None],
    }
}

fn hysteresis_value() -> serde_json::Value {
    let f = WeightsFile::from_compensator(&trained(NnVariant::Two, true), &Workspace::default())
        .with_learned(Some(&learned_circle()))
        .with_hysteresis(Some(&hysteresis_model()));
    serde_json::from_str(&f.to_json_string()).unwrap()
}

/// A hysteresis model goes into a version 4 (and later) file and comes back bit for bit,
/// beside the networks and the learned correction.
#[test]
fn a_hysteresis_model_round_trips() {
    let v = hysteresis_value();
    assert_eq!(v["version"], VERSION);
    assert_eq!(v["hysteresis"]["model"], "pi-ramp-cells");
    assert!(v["hysteresis"]["y"].is_null());
    let file = WeightsFile::from_value(v).unwrap();
    let w = file.clone().into_weights().unwrap();
    assert_eq!(w.hysteresis, Some(hysteresis_model()));
    assert_eq!(w.learned, Some(learned_circle()));
    assert_eq!(w.compensator, trained(NnVariant::Two, true));
    assert!(
        WeightsFile::parse(&file.with_hysteresis(None).to_json_string())
            .unwrap()
            .hysteresis()
            .unwrap()
            .is_none()
    );
}

/// A model whose fit reported no residual is saved with `null` residuals and reads back
/// without one (it was written as 0 and read back as a perfect fit); one residual without
/// the other is refused.
#[test]
fn a_model_without_a_residual_reads_back_without_one() {
    let mut model = hysteresis_model();
    model.residual_um = [None, None];
    let f = WeightsFile::from_compensator(&trained(NnVariant::Two, true), &Workspace::default())
        .with_hysteresis(Some(&model));
    let v: serde_json::Value = serde_json::from_str(&f.to_json_string()).unwrap();
    let x = &v["hysteresis"]["x"];
    assert!(
        x["residual_rms_um"].is_null() && x["residual_max_um"].is_null(),
        "{x}"
    );
    let back = WeightsFile::from_value(v.clone()).unwrap();
    assert_eq!(back.into_weights().unwrap().hysteresis, Some(model));
    // A residual known for one of the two figures only.
    let mut v = v;
    v["hysteresis"]["x"]["residual_rms_um"] = serde_json::json!(0.1);
    let mut f: WeightsFile = serde_json::from_value(v).unwrap();
    f.checksum = f.compute_checksum();
    match WeightsFile::from_value(serde_json::to_value(&f).unwrap()).unwrap_err() {
        WeightsError::Shape(m) => assert!(m.contains("both null"), "{m}"),
        e => panic!("expected a shape error, got {e}"),
    }
}

/// A file of the version 3 build (networks and a learned correction, its checksum as that
/// build computed it) still loads, with no hysteresis model.
#[test]
fn version_3_files_still_load_and_verify() {
    let text = include_str!("../../tests/data/weights-v3-learned.json");
    let file = WeightsFile::parse(text).unwrap();
    assert_eq!(file.version, 3);
    assert!(file.learned().unwrap().is_some());
    let w = file.into_weights().unwrap();
    assert!(w.hysteresis.is_none());
    assert!(w.compensator.is_trained());
    // Relabelled as version 4 its checksum no longer matches.
    let mut v: serde_json::Value = serde_json::from_str(text).unwrap();
    v["version"] = serde_json::json!(4);
    assert!(matches!(
        WeightsFile::from_value(v).unwrap_err(),
        WeightsError::Checksum { .. }
    ));
}

/// The checksum covers the hysteresis section: one changed number anywhere in it, or its
/// removal, is a mismatch.
#[test]
fn the_checksum_covers_the_hysteresis_model() {
    let edits: [(&str, Edit); 6] = [
        ("a weight", |v| {
            v["hysteresis"]["x"]["weights"][3] = serde_json::json!(6.5)
        }),
        ("the offset", |v| {
            v["hysteresis"]["x"]["offset_um"] = serde_json::json!(-1.0)
        }),
        ("the grid's start", |v| {
            v["hysteresis"]["x"]["u_min"] = serde_json::json!(0.25)
        }),
        ("the linear weight", |v| {
            v["hysteresis"]["x"]["linear_um_per_duty"] = serde_json::json!(2.0)
        }),
        ("the residual", |v| {
            v["hysteresis"]["x"]["residual_rms_um"] = serde_json::json!(0.1)
        }),
        ("its removal", |v| {
            v.as_object_mut().unwrap().remove("hysteresis");
        }),
    ];
    for (what, edit) in edits {
        let mut v = hysteresis_value();
        edit(&mut v);
        match WeightsFile::from_value(v).unwrap_err() {
            WeightsError::Checksum { .. } => {}
            e => panic!("{what}: expected a checksum mismatch, got {e}"),
        }
    }
}

/// Corrupt or inconsistent hysteresis sections are refused (whatever the checksum), and
/// the error says what is wrong.
#[test]
fn impossible_hysteresis_models_are_refused() {
    let edits: [(&str, Edit, &str); 8] = [
        (
            "a negative weight",
            |v| v["hysteresis"]["x"]["weights"][2] = serde_json::json!(-0.5),
            "not invertible",
        ),
        (
            "no least slope",
            |v| v["hysteresis"]["x"]["linear_um_per_duty"] = serde_json::json!(0.0),
            "not invertible",
        ),
        (
            "a weight missing",
            |v| {
                v["hysteresis"]["x"]["weights"]
                    .as_array_mut()
                    .unwrap()
                    .pop();
            },
            "needs 15 weights",
        ),
        (
            "a grid too large",
            |v| v["hysteresis"]["x"]["grid"] = serde_json::json!(40),
            "grid",
        ),
        (
            "another model",
            |v| v["hysteresis"]["model"] = serde_json::json!("preisach"),
            "unknown",
        ),
        (
            "no axis",
            |v| v["hysteresis"]["x"] = serde_json::Value::Null,
            "no axis",
        ),
        (
            "an absurd weight",
            |v| v["hysteresis"]["x"]["weights"][1] = serde_json::json!(1e9),
            "exceeds",
        ),
        (
            "in a version 3 file",
            |v| v["version"] = serde_json::json!(3),
            "version 4",
        ),
    ];
    for (what, edit, says) in edits {
        let mut v = hysteresis_value();
        edit(&mut v);
        let mut f: WeightsFile = serde_json::from_value(v).unwrap();
        f.checksum = f.compute_checksum();
        let e = WeightsFile::from_value(serde_json::to_value(&f).unwrap()).unwrap_err();
        assert!(
            matches!(e, WeightsError::Shape(_) | WeightsError::OutOfBounds(_)),
            "{what}: {e}"
        );
        assert!(e.to_string().contains(says), "{what}: {e}");
    }
    let mut v = hysteresis_value();
    v["hysteresis"]["x"]["offset_um"] = serde_json::json!("a string");
    assert!(matches!(
        WeightsFile::from_value(v).unwrap_err(),
        WeightsError::Json(_)
    ));
}

/// Writes the version 3 fixture (run once by hand: `cargo test -p pas-core --lib
/// write_v3_fixture -- --ignored`).
#[test]
#[ignore]
fn write_v3_fixture() {
    let mut f =
        WeightsFile::from_compensator(&trained(NnVariant::Two, true), &Workspace::default())
            .with_learned(Some(&learned_circle()));
    f.version = 3;
    f.checksum = f.compute_checksum();
    std::fs::write("tests/data/weights-v3-learned.json", f.to_json_string()).unwrap();
}

/// A `state` compensator goes into a version 5 file (its inputs named with the play radii)
/// and comes back equal; relabelled version 4 (checksum recomputed) it is refused, as is the
/// file with one weight changed.
#[test]
fn a_state_compensator_round_trips_in_version_5_and_is_refused_older_or_corrupt() {
    let cfg = NnConfig {
        variant: NnVariant::State,
        ..NnConfig::default()
    };
    let mut comp = Compensator::new(&cfg, 11);
    comp.learn([0.4, 0.6], [0.0; AXES], [0.1, -0.1], [true; AXES]);
    let text = WeightsFile::from_compensator(&comp, &Workspace::default()).to_json_string();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["version"], 5);
    assert_eq!(v["variant"], "state");
    assert_eq!(v["nets"][1]["inputs"][1], "y_play_0.03_d");
    let back = WeightsFile::parse(&text)
        .unwrap()
        .into_compensator()
        .unwrap();
    assert_eq!(back.nets(), comp.nets());
    assert_eq!(back.config().variant, NnVariant::State);
    let old = resigned(&v, |f| f.version = 4);
    let err = WeightsFile::parse(&old.to_string()).unwrap_err();
    assert!(err.to_string().contains("version 5"), "{err}");
    let corrupt = text.replacen("\"x_ref_n\"", "\"x_ref\"", 1);
    assert!(WeightsFile::parse(&corrupt).is_err());
}
