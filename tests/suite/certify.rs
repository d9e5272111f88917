//! Tests for `certify`: configuration resolution, policy statements, and the schema contract.

use riskcert::certify::config::{self, ConfigError, ConfigSources, Method, Preset, SampleUnit};
use serde_json::{Map, Value, json};

fn resolve(sets: &[&str]) -> Result<config::Config, ConfigError> {
    let sources = ConfigSources::default().with_sets(sets.iter().copied())?;
    config::resolve(&sources, &Map::new())
}

/// The defaults are the `tight` preset, every setting written out, and the schema's required
/// config keys are all present in the serialized config.
#[test]
fn defaults_are_written_out() {
    let c = resolve(&[]).unwrap();
    assert_eq!(c.preset, Preset::Tight);
    let v = serde_json::to_value(&c).unwrap();
    for key in [
        "preset",
        "method",
        "portions",
        "sample_unit",
        "stride",
        "discount",
        "excess_gamma",
        "delta",
        "delta_mc",
        "loss",
        "seed",
    ] {
        assert!(v.get(key).is_some(), "config lacks {key}");
    }
    assert_eq!(v["loss"]["kind"], "clipped_squared");
    assert_eq!(c.portions, vec![0.03, 0.07, 0.13, 0.25, 0.5, 1.0]);
}

/// Dot-path `--set`s reach nested keys, parse lists and numbers, and `preset=paper` switches
/// the defaults it owns while explicit settings still win.
#[test]
fn sets_and_presets() {
    let c = resolve(&[
        "preset=paper",
        "loss.clip=500000",
        "return_range=0,3000",
        "train.lr=0.01",
    ])
    .unwrap();
    assert_eq!(c.preset, Preset::Paper);
    assert_eq!(c.loss.clip, Some(500000.0));
    assert_eq!(c.return_range, Some([0.0, 3000.0]));
    assert_eq!(c.train.lr, 0.01);
    assert_eq!(c.train.batch_size, 32);
    assert_eq!(c.mc_draws, 1);
    let c = resolve(&[
        "method=nr-i",
        "sample_unit=transition",
        "portions=0.25,0.5,1",
    ])
    .unwrap();
    assert_eq!(c.method, Method::NrI);
    assert_eq!(c.sample_unit, SampleUnit::Transition);
    assert_eq!((c.stages, c.portions.clone()), (3, vec![0.25, 0.5, 1.0]));
    let c = resolve(&["portions=geometric", "stages=4"]).unwrap();
    assert_eq!(c.portions, vec![0.125, 0.25, 0.5, 1.0]);
    let c = resolve(&["portions=uniform", "stages=4"]).unwrap();
    assert_eq!(c.portions, vec![0.25, 0.5, 0.75, 1.0]);
    // One hidden layer: a bare width is a one-element list, as a bare fraction is for
    // `portions`.
    for one in ["model.hidden=64", "model.hidden=[64]"] {
        assert_eq!(resolve(&[one]).unwrap().model.hidden, vec![64], "{one}");
    }
    assert_eq!(
        resolve(&["model.hidden=64,32"]).unwrap().model.hidden,
        vec![64, 32]
    );
}

/// An unknown key close to a known one (a typo, or a known key's last segment alone) names
/// it as a suggestion; one close to none suggests nothing.
#[test]
fn unknown_keys_suggest_the_closest_known_key() {
    for (set, suggested) in [
        ("modle.hidden=[3]", Some("model.hidden")),
        ("loss.clp=5", Some("loss.clip")),
        ("clip=5", Some("loss.clip")),
        ("epochs=3", Some("train.epochs")),
        ("stage=3", Some("stages")),
        ("zzzz=1", None),
    ] {
        assert_suggests(set, suggested);
    }
}

/// `set` is refused with "did you mean `suggested`?", or with no suggestion.
fn assert_suggests(set: &str, suggested: Option<&str>) {
    let e = resolve(&[set]).expect_err(set).to_string();
    match suggested {
        Some(k) => assert!(e.contains(&format!("did you mean `{k}`?")), "{set}: {e}"),
        None => assert!(!e.contains("did you mean"), "{set}: {e}"),
    }
}

/// A value outside a closed set close to an allowed one (a typo, another case, `_` for `-`)
/// names it as a suggestion; one close to none suggests nothing.
#[test]
fn bad_choices_suggest_the_closest_allowed_value() {
    for (set, suggested) in [
        ("method=recursve", Some("recursive")),
        ("method=NR_I", Some("nr-i")),
        ("sample_unit=Transition", Some("transition")),
        ("preset=tigth", Some("tight")),
        ("portions=geometrc", Some("geometric")),
        ("method=zzzz", None),
    ] {
        assert_suggests(set, suggested);
    }
}

/// Unknown keys and bad values are errors that name the key.
#[test]
fn bad_settings_name_the_key() {
    for (set, key) in [
        ("loss.clipp=1", "loss.clipp"),
        ("nonsense=1", "nonsense"),
        ("delta=0", "delta"),
        ("delta=1.5", "delta"),
        ("delta_mc=abc", "delta_mc"),
        ("stages=0", "stages"),
        ("stages=1000000", "stages"),
        ("stages=5", "stages"),
        ("loss.clip=-3", "loss.clip"),
        ("return_range=5,1", "return_range"),
        // Finite ends whose width R_max − R_min is not: every return statement would be NaN.
        ("return_range=-1e308,1e308", "return_range"),
        ("train.statement_patience=0", "train.statement_patience"),
        ("train.patience=0", "train.patience"),
        ("portions=0.5,0.4,1", "portions"),
        ("method=magic", "method"),
        ("preset=loose", "preset"),
        ("policy.cvar_alpha=0", "policy.cvar_alpha"),
        // So small that a share of it underflows: refused before the fit, not after it.
        ("delta=1e-320", "delta"),
        ("delta_mc=5e-324", "delta_mc"),
        ("policy.delta=5e-324", "policy.delta"),
    ] {
        let e = resolve(&[set]).expect_err(set);
        assert!(e.to_string().contains(&format!("`{key}`")), "{set}: {e}");
    }
    // The smallest δ the check accepts; below it a confidence 1 − δ reads 1 (re-probe).
    for set in ["delta=1e-15", "delta_mc=1e-15", "policy.delta=1e-15"] {
        resolve(&[set]).unwrap_or_else(|e| panic!("{set}: {e}"));
    }
    for set in ["delta=9e-16", "delta_mc=1e-300", "policy.delta=1e-300"] {
        let key = set.split('=').next().unwrap();
        let e = resolve(&[set]).expect_err(set).to_string();
        assert!(
            e.contains(&format!("`{key}`")) && e.contains("below 1e-15"),
            "{set}: {e}"
        );
    }
    assert!(matches!(
        resolve(&["noequals"]),
        Err(ConfigError::Syntax(_))
    ));
}

/// Each setting with a closed set of values refuses any other value, from `--set` and from a
/// config file, with an error naming the key and every allowed value (a string outside the set
/// and a value of the wrong type alike).
#[test]
fn closed_settings_name_the_key_and_the_allowed_values() {
    let cases: [(&str, &[&str]); 8] = [
        ("backend", &["flex", "ndarray"]),
        ("model.mean_init", &["kaiming_uniform", "zero"]),
        ("model.standardize", &["none", "first_portion"]),
        ("policy.failure", &["terminated", "terminated_or_truncated"]),
        ("loss.kind", &["clipped_squared"]),
        ("method", &["recursive", "nr-ni", "nr-i", "best", "select"]),
        ("sample_unit", &["episode", "transition"]),
        ("preset", &["tight", "paper"]),
    ];
    // `portions` takes a schedule name or a list; a bad name names `portions` and the schedules.
    let e = resolve(&["portions=fibonacci"]).unwrap_err().to_string();
    assert!(
        e.contains("`portions`") && e.contains("`fibonacci`") && e.contains("`geometric`"),
        "{e}"
    );
    for (key, allowed) in cases {
        for bad in ["bogus", "5", "[1,2]"] {
            let set = format!("{key}={bad}");
            let e = resolve(&[&set]).expect_err(&set).to_string();
            assert!(e.contains(&format!("`{key}`")), "{set}: {e}");
            for a in allowed {
                assert!(e.contains(&format!("`{a}`")), "{set}: {e} lacks `{a}`");
            }
        }
        // The same value from a config file, nested as the certificate writes it.
        let mut file = json!("bogus");
        for part in key.rsplit('.') {
            file = json!({ part: file });
        }
        let sources = ConfigSources {
            file: Some(file),
            sets: Vec::new(),
            ..Default::default()
        };
        let e = config::resolve(&sources, &Map::new())
            .expect_err(key)
            .to_string();
        assert!(
            e.contains(&format!("`{key}`")) && e.contains("`bogus`"),
            "{e}"
        );
        assert!(e.contains(&format!("`{}`", allowed[0])), "{e}");
    }
}

/// The typed settings keep their JSON spellings: a resolved config writes `flex`,
/// `kaiming_uniform`, `first_portion`, `terminated` and `clipped_squared` as before, every
/// allowed value is accepted, and a certificate's `config` reads back to the same settings.
#[test]
fn typed_settings_keep_their_json_spellings() {
    let c = resolve(&[]).unwrap();
    let v = serde_json::to_value(&c).unwrap();
    assert_eq!(v["backend"], "flex");
    assert_eq!(v["model"]["mean_init"], "kaiming_uniform");
    assert_eq!(v["model"]["standardize"], "first_portion");
    assert_eq!(v["policy"]["failure"], "terminated");
    assert_eq!(v["loss"]["kind"], "clipped_squared");
    let back: config::Config = serde_json::from_value(v).unwrap();
    assert_eq!(back, c);
    let c = resolve(&[
        "backend=ndarray",
        "model.mean_init=zero",
        "model.standardize=none",
        "policy.failure=terminated_or_truncated",
        "loss.kind=clipped_squared",
    ])
    .unwrap();
    assert_eq!(c.backend, config::Backend::NdArray);
    assert_eq!(c.model.mean_init, config::MeanInit::Zero);
    assert_eq!(c.model.standardize, config::Standardize::None);
    assert_eq!(
        c.policy.failure,
        config::FailureEvent::TerminatedOrTruncated
    );
    assert_eq!(c.loss.kind, config::LossKind::ClippedSquared);
    let v = serde_json::to_value(&c).unwrap();
    assert_eq!(
        (
            &v["backend"],
            &v["model"]["mean_init"],
            &v["model"]["standardize"]
        ),
        (&json!("ndarray"), &json!("zero"), &json!("none"))
    );
    assert_eq!(v["policy"]["failure"], "terminated_or_truncated");
}

/// Declared metadata fills unset settings (time limit → time feature in `tight`, the
/// paper's stride for Ant, the discount the recorder writes: it was ignored, probe), and
/// explicit settings win over metadata.
#[test]
fn metadata_fills_declared_settings() {
    let meta = json!({"discount": 0.5}).as_object().unwrap().clone();
    assert_eq!(
        config::resolve(&ConfigSources::default(), &meta)
            .unwrap()
            .discount,
        0.5
    );
    let s = ConfigSources::default()
        .with_sets(["discount=0.9"])
        .unwrap();
    assert_eq!(config::resolve(&s, &meta).unwrap().discount, 0.9);
    let meta = json!({"discount": 1.5}).as_object().unwrap().clone();
    let e = config::resolve(&ConfigSources::default(), &meta).unwrap_err();
    assert!(e.to_string().contains("metadata `discount`"), "{e}");
    let meta: Map<String, Value> =
        json!({"env_id": "Ant-v4", "max_episode_steps": 1000, "return_range": [0, 6000]})
            .as_object()
            .unwrap()
            .clone();
    let c = config::resolve(&ConfigSources::default(), &meta).unwrap();
    assert_eq!(
        (c.time_limit, c.time_feature, c.stride),
        (Some(1000), true, 5)
    );
    assert_eq!(c.return_range, Some([0.0, 6000.0]));
    let s = ConfigSources::default()
        .with_sets(["time_feature=false", "stride=2"])
        .unwrap();
    let c = config::resolve(&s, &meta).unwrap();
    assert_eq!((c.time_feature, c.stride), (false, 2));
    // A time feature without a declared limit is refused, naming the key.
    let e = resolve(&["time_feature=true"]).unwrap_err();
    assert!(e.to_string().contains("time_limit"), "{e}");
    // A bad declared value names the key plainly and says where the value came from.
    let meta: Map<String, Value> = json!({"return_range": "abc", "max_episode_steps": -5})
        .as_object()
        .unwrap()
        .clone();
    let e = config::resolve(&ConfigSources::default(), &meta).unwrap_err();
    assert!(
        e.to_string()
            .starts_with("bad value for config key `return_range`: ")
            && e.to_string().contains("metadata `return_range`"),
        "{e}"
    );
    let s = ConfigSources::default()
        .with_sets(["return_range=0,1"])
        .unwrap();
    let e = config::resolve(&s, &meta).unwrap_err();
    assert!(
        e.to_string()
            .starts_with("bad value for config key `time_limit`: -5 is negative")
            && e.to_string().contains("metadata `max_episode_steps`"),
        "{e}"
    );
}

/// A whole number written as a float (`2.0`, `1e3`, a writer's `40.0`) is that number
/// wherever a count goes, from `--set`, a config file or the metadata; a fraction, a float
/// at or past 2^53, and an object are not.
#[test]
fn whole_numbers_written_as_floats_are_counts() {
    // An object is no value of any setting (it used to panic restoring the old value).
    for set in ["seed={}", "loss.clip={}", "return_range={}"] {
        let e = resolve(&[set]).unwrap_err().to_string();
        assert!(
            e.contains("{} is an object, not a value of this setting"),
            "{set}: {e}"
        );
    }
    // 2^53 + 1 written as a float reads as 2^53: not taken for a count.
    assert!(resolve(&["seed=9007199254740993.0"]).is_err());
    let c = resolve(&["stages=2.0", "seed=1e3", "time_limit=40.0"]).unwrap();
    assert_eq!((c.stages, c.seed, c.time_limit), (2, 1000, Some(40)));
    let meta = json!({"max_episode_steps": 40.0})
        .as_object()
        .unwrap()
        .clone();
    let c = config::resolve(&ConfigSources::default(), &meta).unwrap();
    assert_eq!(c.time_limit, Some(40));
    let e = resolve(&["stages=2.5"]).unwrap_err().to_string();
    assert!(e.contains("2.5 is not a whole number"), "{e}");
}

/// Two settings of one source that contradict each other are refused, naming both, rather
/// than one dropped in silence: a list of `portions` with another `portion_schedule`, or
/// `stages` other than the list's length. Across sources the later wins, as for any key.
#[test]
fn contradicting_settings_of_one_source_are_refused() {
    let e = resolve(&["portions=0.5,1", "portion_schedule=geometric"]).unwrap_err();
    assert!(
        matches!(e, ConfigError::Contradiction { .. })
            && e.to_string().contains(
                "`portions` contradicts `portion_schedule` in the settings given one by one"
            ),
        "{e}"
    );
    let e = resolve(&["portions=geometric", "portion_schedule=paper"]).unwrap_err();
    assert!(e.to_string().contains("contradicts"), "{e}");
    let e = resolve(&["stages=4", "portions=0.5,1"])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("4 stages, but `portions` lists 2 cumulative fractions"),
        "{e}"
    );
    // Agreeing spellings are no contradiction; a later source overrides an earlier one.
    assert_eq!(
        resolve(&["portions=0.5,1", "portion_schedule=explicit", "stages=2"])
            .unwrap()
            .stages,
        2
    );
    let file = ConfigSources {
        file: Some(json!({"portions": [0.5, 1.0]})),
        sets: Vec::new(),
        ..Default::default()
    }
    .with_sets(["portion_schedule=geometric", "stages=4"])
    .unwrap();
    let c = config::resolve(&file, &Map::new()).unwrap();
    // A list given after a file's `stages` sets the stages (the re-probe's regression).
    let later_list = ConfigSources {
        file: Some(json!({"stages": 2, "portion_schedule": "geometric"})),
        sets: Vec::new(),
        ..Default::default()
    }
    .with_sets(["portions=0.25,0.5,1"])
    .unwrap();
    assert_eq!(config::resolve(&later_list, &Map::new()).unwrap().stages, 3);
    assert_eq!(
        (c.portion_schedule, c.stages),
        (config::Schedule::Geometric, 4)
    );
    let both_in_file = ConfigSources {
        file: Some(json!({"portions": [0.25, 1.0], "portion_schedule": "geometric"})),
        sets: Vec::new(),
        ..Default::default()
    };
    let e = config::resolve(&both_in_file, &Map::new()).unwrap_err();
    assert!(e.to_string().contains("in the config file"), "{e}");
    // The schedule's own fractions beside its name (as a certificate's `config` writes
    // them) say one thing: the list, read as given, under the schedule's name (it was read
    // back as `explicit`, so a reproduced certificate's `config` differed, probe).
    let as_written = ConfigSources {
        file: Some(json!({"portions": [0.5, 1.0], "portion_schedule": "geometric"})),
        sets: Vec::new(),
        ..Default::default()
    };
    let c = config::resolve(&as_written, &Map::new()).unwrap();
    assert_eq!((c.portions.clone(), c.stages), (vec![0.5, 1.0], 2));
    assert_eq!(c.portion_schedule, config::Schedule::Geometric);
    // Beside its schedule's name, the list still sets the stages: another count, in its
    // source or a later one, is refused as with an explicit list (it was dropped, re-probe).
    for (file, sets) in [
        (
            json!({"portion_schedule": "paper", "portions": [0.5, 1.0], "stages": 6}),
            &[][..],
        ),
        (
            json!({"portion_schedule": "uniform", "portions": [0.5, 1.0]}),
            &["stages=4"][..],
        ),
    ] {
        let s = ConfigSources {
            file: Some(file.clone()),
            sets: Vec::new(),
            ..Default::default()
        }
        .with_sets(sets.iter().copied())
        .unwrap();
        let e = config::resolve(&s, &Map::new()).unwrap_err().to_string();
        assert!(
            e.contains("`portions` lists 2 cumulative fractions"),
            "{file}: {e}"
        );
    }
    // A single number is the one-portion list, under its schedule's name too (it was
    // refused as a contradiction while `[1]` was not, second re-probe).
    let c = resolve(&[
        "portion_schedule=geometric",
        "portions=1",
        "model.standardize=none",
    ])
    .unwrap();
    assert_eq!(
        (c.portion_schedule, c.stages),
        (config::Schedule::Geometric, 1)
    );
    let e = resolve(&["portion_schedule=uniform", "portions=0.5,1", "stages=3"]).unwrap_err();
    assert!(e.to_string().contains("3 stages, but"), "{e}");
    // Every schedule's own config, given back whole, resolves to itself.
    for sets in [
        &["preset=paper"][..],
        &["portions=geometric", "stages=4"],
        &["portions=uniform", "stages=3"],
        &["portions=0.3,1"],
    ] {
        let c = resolve(sets).unwrap();
        let back = ConfigSources {
            file: Some(serde_json::to_value(&c).unwrap()),
            sets: Vec::new(),
            ..Default::default()
        };
        let again = config::resolve(&back, &Map::new()).unwrap();
        assert_eq!(
            serde_json::to_value(&again).unwrap(),
            serde_json::to_value(&c).unwrap(),
            "{sets:?}"
        );
    }
}

/// The upload's metadata and a config file are held to what they say: an `env_id` that is
/// no string is an error (the stride is chosen from it), in any case (`ant-v4` is Ant's);
/// an inverted `return_range` says it came from the metadata; an empty section of a config
/// file sets nothing, and a file that is no object says what it is.
#[test]
fn metadata_and_config_files_are_held_to_their_words() {
    let meta = |v: Value| v.as_object().unwrap().clone();
    let e = config::resolve(&ConfigSources::default(), &meta(json!({"env_id": 5})))
        .unwrap_err()
        .to_string();
    assert!(e.contains("metadata `env_id` is 5, not a string"), "{e}");
    let c = config::resolve(
        &ConfigSources::default(),
        &meta(json!({"env_id": "ant-v4"})),
    )
    .unwrap();
    assert_eq!(c.stride, 5);
    let e = config::resolve(
        &ConfigSources::default(),
        &meta(json!({"return_range": [50, 0]})),
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("return_range") && e.contains("the upload's metadata `return_range`"),
        "{e}"
    );
    assert!(config::check_file(&json!({"planning": {}, "loss": {"clip": 10}})).is_ok());
    let e = config::check_file(&json!([1])).unwrap_err().to_string();
    assert!(
        e.starts_with("the config file must hold a JSON object of settings")
            && e.ends_with("not an array"),
        "{e}"
    );
}

/// A value of the wrong kind is explained in the setting's words, not serde's ("expected
/// usize"), naming the offending item of a list; numbers print in their short form. A count
/// out of range is given the setting's own range (settings probe: `stages=1e20` was told
/// "from 0 to 18446744073709551615", `stride=-1` "≥ 0" where 0 is refused too), and a list
/// of portions over the stages cap names `portions`, not `stages`.
#[test]
fn wrong_kinds_of_values_are_explained() {
    for (set, says) in [
        ("stride=-1", "-1 is negative: give a whole number ≥ 1"),
        ("train.epochs=2.5", "2.5 is not a whole number"),
        ("stride=abc", "`abc` is not a whole number ≥ 1"),
        (
            "stages=99999999999999999999",
            "1e20 is too large: give a whole number from 1 to 64",
        ),
        (
            "mc_draws=99999999999999999999",
            "too large: give a whole number from 1 to 100000",
        ),
        (
            "bound_start=-2",
            "-2 is negative: give a whole number from 1 to 64",
        ),
        (
            "train.prior_epochs=-1",
            "-1 is negative: give a whole number from 0 to 1000000",
        ),
        (
            "model.hidden=64,-3",
            "-3 is negative: give a whole number from 1 to 65536",
        ),
        (
            "seed=18446744073709551616",
            "is too large: give a whole number from 0 to 18446744073709551615",
        ),
        ("loss.clip=1e999", "1e999 is too large for a number"),
        ("loss.clip=abc", "`abc` is not a number"),
        ("model.hidden=64,-3", "[64,-3]: -3 is negative"),
        ("return_range=0,abc", "`abc` is not a number"),
        ("baselines=3", "3 is not true or false"),
        ("model.init_log_var=1e308", "1e308: a log-variance"),
        ("return_range=-1e308,1e308", "[-1e308, 1e308]"),
    ] {
        let e = resolve(&["loss.clip=10", set]).expect_err(set).to_string();
        assert!(e.contains(says), "{set}: {e}");
        assert!(!e.contains("expected") && e.len() < 300, "{set}: {e}");
    }
    // A number in quotes (an upload's metadata, a config file) is shown as the string it is.
    let mut metadata = Map::new();
    metadata.insert("max_episode_steps".into(), json!("4"));
    let e = config::resolve(&ConfigSources::default(), &metadata)
        .expect_err("a quoted number")
        .to_string();
    assert!(
        e.contains("the string \"4\" is not a whole number ≥ 1: write the number without quotes"),
        "{e}"
    );
    for (len, key) in [(65, "`portions`"), (5_000, "`portions`")] {
        let list = vec!["0.5"; len].join(",");
        let e = resolve(&["loss.clip=10", &format!("portions={list}")])
            .expect_err("a long list")
            .to_string();
        assert!(
            e.contains(key)
                && e.contains(&format!(
                    "the list has {len} cumulative fractions: at most 64"
                )),
            "{len}: {e}"
        );
    }
}

/// A refused value is quoted in at most about a hundred characters, marked `…` where cut,
/// whatever its kind and wherever it came from (a `--set`, the config file, the upload's
/// metadata): the service answers a `422` with this message, and a 64 KiB setting must not
/// come back whole, nor fill the log.
#[test]
fn long_refused_values_are_quoted_clipped() {
    let long = |c: char| c.to_string().repeat(10_000);
    let mut refusals: Vec<(String, ConfigError)> = Vec::new();
    for (key, value) in [
        ("method", long('y')),
        ("preset", long('p')),
        ("portions", long('z')),
        ("loss.clip", long('9')),
        ("stages", long('x')),
        ("baselines", long('b')),
        ("model.hidden", format!("1,{}", long('h'))),
        ("seed", format!("{{\"a\": \"{}\"}}", long('o'))),
    ] {
        let e = resolve(&[&format!("{key}={value}")]).unwrap_err();
        refusals.push((key.to_string(), e));
    }
    let file_values = [
        (
            "model.hidden",
            json!({"model": {"hidden": [64, long('a')]}}),
        ),
        ("return_range", json!({"return_range": [long('r'), 1]})),
        ("time_limit", json!({"time_limit": [long('t')]})),
    ];
    for (key, file) in file_values {
        let sources = ConfigSources {
            file: Some(file),
            sets: vec![],
            ..Default::default()
        };
        let e = config::resolve(&sources, &Map::new()).unwrap_err();
        refusals.push((key.to_string(), e));
    }
    let metadata = [
        ("stride", json!({"env_id": {"name": long('e')}})),
        ("return_range", json!({"return_range": long('m')})),
        ("time_limit", json!({"max_episode_steps": long('s')})),
    ];
    for (key, meta) in metadata {
        let meta = meta.as_object().unwrap().clone();
        let e = config::resolve(&ConfigSources::default(), &meta).unwrap_err();
        refusals.push((key.to_string(), e));
    }
    for (key, e) in refusals {
        let text = e.to_string();
        assert!(text.contains(&format!("`{key}`")), "{key}: {text}");
        assert!(text.contains('…'), "{key}: not marked as cut: {text}");
        assert!(
            text.chars().count() < 600,
            "{key}: {} characters: {text}",
            text.len()
        );
    }
}
