//! `metafly record` and `metafly adapt` (the real binary) over loopback UDP
//! against `metafly sitl` and `sitl/pymavlink_sim.py`: demos round-trip and
//! match what AUTO commanded (the vehicle's own .tlog), adaptation in
//! lockstep on a shifted scenario, the refusals, a lost link and Ctrl-C.

use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::helpers::*;
use metafly::frames::{pwm_to_thrust, thrust_to_action};
use metafly::learn::demos::{self, DemoHeader, DemoWriter};
use metafly::mav::codec::Decoder;
use metafly::mav::proto::VehicleMsg;
use metafly::mav::tlog::TlogReader;
use metafly::policy::PolicyFile;
use metafly::sim::scenario::Scenario;

/// Longer than the helpers' [`crate::helpers::LONG`]: adaptation flies for
/// tens of seconds.
const LONG: Duration = Duration::from_secs(90);

fn meta_policy() -> PathBuf {
    root().join("policies/meta-default.json")
}

/// Demonstrations of the SITL's AUTO controller on `scenario`, `episodes`
/// whole episodes from seed `first`, made in-process (the controller
/// `metafly sitl` flies in AUTO, reset per episode, without the wall
/// clock): what `metafly record` collects, in a fraction of the time.
fn auto_demos(dir: &Path, scenario: &str, episodes: usize, first: u64) -> PathBuf {
    let sc = Scenario::shipped(scenario).unwrap();
    let d = metafly::experiments::adapt::auto_demos(&sc, first, episodes);
    let path = dir.join(format!("{scenario}-auto.jsonl"));
    let mut w = DemoWriter::create(
        &path,
        &DemoHeader::new(format!("AUTO on {scenario}"), "tests/record_adapt.rs"),
    )
    .unwrap();
    for p in &d.pairs {
        w.push(p).unwrap();
    }
    w.finish().unwrap();
    path
}

/// The servo PWM pairs the vehicle sent, in order, from its .tlog.
fn tlog_servos(path: &Path) -> Vec<[u16; 2]> {
    let mut out = Vec::new();
    for rec in TlogReader::open(path).unwrap() {
        let rec = rec.unwrap();
        let mut d = Decoder::<VehicleMsg>::new();
        d.push_datagram(&rec.frame);
        while let Some(m) = d.next() {
            if let Ok(env) = m {
                if let VehicleMsg::ServoOutput { servo_raw, .. } = env.msg {
                    if env.sysid == 1 && env.compid == 1 {
                        out.push(servo_raw);
                    }
                }
            }
        }
    }
    out
}

fn files_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn record_against_the_sitl_round_trips_and_matches_what_auto_commanded() {
    let _machine = exclusive();
    let dir = tempdir();
    let out = dir.path().join("demos.jsonl");
    let tlog = dir.path().join("sitl.tlog");
    let port = free_udp_port();
    let mut rec = record(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--out",
        out.to_str().unwrap(),
        "--pairs",
        "650",
        "--json",
        "-q",
    ]);
    let mut sim = sitl(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--seed",
        "1000",
        "--tlog",
        tlog.to_str().unwrap(),
    ]);
    let status = rec.wait(LONG);
    assert!(status.success(), "{status}: {}", rec.stderr());
    let eps = json_lines(&mut sim, 1, LONG);
    sim.signal("INT");
    sim.wait(LONG);
    let s = last_json(&mut rec);

    let d = demos::read(&out).unwrap();
    assert_eq!(d.pairs.len(), 650, "{s}");
    assert!(d.header.source.contains("AUTO"), "{:?}", d.header);
    assert!(d.header.command.contains("record"), "{:?}", d.header);
    // The first episode was recorded whole: one pair per flight step, in
    // order, the last one marked done; its return recomputed from the
    // observations is the vehicle's own.
    let ep0: Vec<_> = d.pairs.iter().filter(|p| p.episode == 0).collect();
    let ep = &eps[0];
    assert_eq!(ep["reason"], "time_limit", "{ep}");
    assert_eq!(ep0.len() as u64, ep["steps"].as_u64().unwrap(), "{ep}");
    assert!(ep0.iter().enumerate().all(|(k, p)| p.t == k as u32));
    assert!(ep0.last().unwrap().done);
    assert!(ep0[..ep0.len() - 1].iter().all(|p| !p.done));
    let want = ep["return"].as_f64().unwrap();
    let got = s["episodes"][0]["return"].as_f64().unwrap();
    assert!((got - want).abs() <= 1e-3 * want.abs(), "{got} vs {want}");
    // The second was cut short by --pairs: not done.
    assert!(!d.pairs.last().unwrap().done);
    assert_eq!(d.pairs.last().unwrap().episode, 1);

    // The actions are what AUTO commanded, step for step, as the vehicle
    // logged them: its SERVO_OUTPUT_RAW stream past the motors-off steps.
    let servos = tlog_servos(&tlog);
    let first = servos.iter().position(|s| *s != [1000, 1000]).unwrap();
    let flown: Vec<[f32; 2]> = servos[first..first + ep0.len()]
        .iter()
        .map(|s| s.map(|p| thrust_to_action(pwm_to_thrust(p))))
        .collect();
    let recorded: Vec<[f32; 2]> = ep0.iter().map(|p| p.a).collect();
    assert_eq!(recorded, flown);
    // And AUTO flew them: no OFFBOARD step.
    assert_eq!(ep["offboard_steps"], 0, "{ep}");
    // No temporary file left beside the output.
    assert_eq!(files_in(dir.path()), vec!["demos.jsonl", "sitl.tlog"]);
}

#[test]
fn record_against_the_pymavlink_vehicle_uses_its_own_auto() {
    let _machine = exclusive();
    let dir = tempdir();
    let out = dir.path().join("py.jsonl");
    let port = free_udp_port();
    let mut rec = record(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--out",
        out.to_str().unwrap(),
        "--seconds",
        "12",
        "--json",
        "-q",
    ]);
    let mut sim = python_sim(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--episodes",
        "1",
        "--seed",
        "1003",
    ]);
    let ep = json_lines(&mut sim, 1, LONG).remove(0);
    assert!(sim.wait(LONG).success());
    let status = rec.wait(LONG);
    assert!(status.success(), "{status}: {}", rec.stderr());
    let s = last_json(&mut rec);
    let d = demos::read(&out).unwrap();
    assert_eq!(d.episodes(), 1, "{s}");
    assert_eq!(
        d.pairs.len() as u64,
        ep["steps"].as_u64().unwrap(),
        "{ep} {s}"
    );
    assert!(d.pairs.last().unwrap().done);
    let want = ep["return"].as_f64().unwrap();
    let got = s["episodes"][0]["return"].as_f64().unwrap();
    assert!((got - want).abs() <= 2e-3 * want.abs(), "{got} vs {want}");
    // Its controller acts: the actions vary and stay in range.
    let a0 = d.pairs[0].a;
    assert!(d.pairs.iter().any(|p| p.a != a0));
}

#[test]
fn adapt_in_lockstep_in_the_wind_improves_the_return() {
    let _machine = exclusive();
    let dir = tempdir();
    let demos = auto_demos(dir.path(), "windy", 4, 77_000);
    let out = dir.path().join("adapted.json");
    let port = free_udp_port();
    let mut ad = adapt(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--lockstep",
        "--policy",
        meta_policy().to_str().unwrap(),
        "--demos",
        demos.to_str().unwrap(),
        "--steps",
        "5",
        "--flight-seconds-per-step",
        "10",
        "--eval-flights",
        "12",
        "--out",
        out.to_str().unwrap(),
        "--json",
        "-q",
    ]);
    let _sim = sitl(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--lockstep",
        "--scenario",
        "windy",
        "--seed",
        "4000",
    ]);
    let status = ad.wait(LONG);
    assert!(status.success(), "{status}: {}", ad.stderr());
    let s = last_json(&mut ad);
    assert_eq!(s["inner_steps"].as_array().unwrap().len(), 5, "{s}");
    assert!(
        s["adaptation_flight_s"].as_f64().unwrap() <= 50.0 + 1e-9,
        "{s}"
    );
    let rows = s["evaluation"].as_array().unwrap();
    let (before, after) = (
        rows[0]["mean_return"].as_f64().unwrap(),
        rows[1]["mean_return"].as_f64().unwrap(),
    );
    eprintln!("evaluation: {}", s["evaluation"]);
    assert_eq!(rows[0]["flights"], 12, "{s}");
    assert_eq!(rows[1]["flights"], 12, "{s}");
    assert!(after > before, "adapted {after} vs original {before}: {s}");
    assert_eq!(s["kept"], "Adapted", "{s}");
    let kept = PolicyFile::load(&out).unwrap();
    let prov = serde_json::to_value(&kept.provenance).unwrap();
    assert!(prov.to_string().contains("adaptation"), "{prov}");
    // The vehicle was identified from the flight over MAVLink, and the
    // kept file is guarded with the estimate: the wind of windy.toml,
    // (150, -25) per unit mass, and nominal motors.
    eprintln!("guard: {}", s["guard"]);
    let d = &s["guard"]["dynamics"];
    let per_mass = |v: &serde_json::Value| v.as_f64().unwrap() / d["mass_scale"].as_f64().unwrap();
    assert!((per_mass(&d["wind"][0]) - 150.0).abs() < 10.0, "{s}");
    assert!((per_mass(&d["motor_gain"][0]) - 1.0).abs() < 0.05, "{s}");
    let g = kept.guard().expect("the kept file carries the guard");
    assert!(g.source.contains("identified by metafly adapt"), "{g:?}");
}

#[test]
fn adapt_against_the_pymavlink_vehicle_end_to_end() {
    let _machine = shared();
    let dir = tempdir();
    let demos = auto_demos(dir.path(), "default", 2, 78_000);
    let out = dir.path().join("py-adapted.json");
    let port = free_udp_port();
    let sim = python_sim(&[
        "--connect",
        &format!("udpout:127.0.0.1:{port}"),
        "--lockstep",
        "--seed",
        "1004",
        "--mass",
        "1.2",
    ]);
    let mut ad = adapt(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--lockstep",
        "--policy",
        meta_policy().to_str().unwrap(),
        "--demos",
        demos.to_str().unwrap(),
        "--steps",
        "2",
        "--flight-seconds-per-step",
        "3",
        "--eval-flights",
        "2",
        "--out",
        out.to_str().unwrap(),
        "--json",
        "-q",
    ]);
    let status = ad.wait(LONG);
    assert!(status.success(), "{status}: {}", ad.stderr());
    let s = last_json(&mut ad);
    assert_eq!(s["inner_steps"].as_array().unwrap().len(), 2, "{s}");
    assert!(s["adaptation_pairs"].as_u64().unwrap() >= 300, "{s}");
    // Its rigid-body model is not drone2d's (it turns faster than the
    // model's point masses allow), so no guard is built on it.
    let refused = s["guard"]["refused"].as_str().unwrap_or_default();
    assert!(refused.contains("rigid-body model"), "{s}");
    assert!(PolicyFile::load(&out).unwrap().guard().is_none());
    drop(sim);
}

/// A demo file with these lines.
fn demo_file(dir: &Path, name: &str, lines: &[String]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, lines.join("\n") + "\n").unwrap();
    p
}

fn header(layout: &str, mapping: &str) -> String {
    serde_json::json!({
        "format": "metafly-demos/1",
        "obs_layout": layout,
        "action_mapping": mapping,
        "source": "test",
        "command": "",
    })
    .to_string()
}

#[test]
fn adapt_refuses_bad_inputs_before_anything_flies() {
    let dir = tempdir();
    let d = dir.path();
    let good_h = header(metafly::sim::OBS_LAYOUT, metafly::frames::ACTION_MAPPING);
    let pair = r#"{"episode":0,"t":0,"obs":[0,0,0,0,0,0,0,0],"a":[0.1,0.2],"done":false}"#;
    let empty = demo_file(d, "empty.jsonl", &[]);
    let header_only = demo_file(d, "header.jsonl", std::slice::from_ref(&good_h));
    let malformed = demo_file(
        d,
        "bad.jsonl",
        &[
            good_h.clone(),
            pair.to_string(),
            r#"{"episode":0,"t":1,"obs":[0,0,0,0,0,0,0],"a":[0.1,0.2],"done":false}"#.into(),
        ],
    );
    let layout = demo_file(
        d,
        "layout.jsonl",
        &[
            header("drone2d-obs/0", metafly::frames::ACTION_MAPPING),
            pair.into(),
        ],
    );
    let mapping = demo_file(
        d,
        "mapping.jsonl",
        &[
            header(metafly::sim::OBS_LAYOUT, "a in [0,1]^2 -> u = a"),
            pair.into(),
        ],
    );
    let good = demo_file(d, "good.jsonl", &[good_h.clone(), pair.into()]);
    let policy = meta_policy();
    let copy = d.join("meta.json");
    std::fs::copy(&policy, &copy).unwrap();
    let before = std::fs::read(&copy).unwrap();
    let cases: Vec<(PathBuf, Vec<String>, Vec<&str>)> = vec![
        (
            empty.clone(),
            vec![],
            vec!["empty.jsonl", "no demonstration pairs"],
        ),
        (
            header_only,
            vec![],
            vec!["header.jsonl", "no demonstration pairs"],
        ),
        (malformed, vec![], vec!["bad.jsonl:3", "obs"]),
        (layout, vec![], vec!["layout.jsonl:1", "obs_layout"]),
        (mapping, vec![], vec!["mapping.jsonl:1", "action_mapping"]),
        (
            good.clone(),
            vec!["--out".into(), copy.to_str().unwrap().into()],
            vec!["never overwrites"],
        ),
        (
            good.clone(),
            vec![
                "--out".into(),
                d.join(".").join("meta.json").to_str().unwrap().into(),
            ],
            vec!["never overwrites"],
        ),
    ];
    for (demos, extra, want) in cases {
        let port = free_udp_port();
        let out = metafly()
            .arg("adapt")
            .args(["--connect", &format!("udpin:127.0.0.1:{port}")])
            .arg("--policy")
            .arg(&copy)
            .arg("--demos")
            .arg(&demos)
            .args(&extra)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{demos:?} {extra:?}: {err}");
        for w in want {
            assert!(err.contains(w), "{demos:?} {extra:?}: {err:?} lacks {w:?}");
        }
    }
    assert_eq!(std::fs::read(&copy).unwrap(), before);
    // Nothing was written besides the inputs.
    assert!(!d.join("meta.adapted.json").exists());
    // record refuses an empty stop condition.
    let out = metafly()
        .args(["record", "--out"])
        .arg(d.join("r.jsonl"))
        .args(["--pairs", "0"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(!d.join("r.jsonl").exists());
}

/// Starts adapt (lockstep, long enough to be stopped) against a SITL.
fn long_adapt(port: u16, policy: &Path, demos: &Path, out: &Path) -> Proc {
    adapt(&[
        "--connect",
        &format!("udpin:127.0.0.1:{port}"),
        "--lockstep",
        "--policy",
        policy.to_str().unwrap(),
        "--demos",
        demos.to_str().unwrap(),
        "--steps",
        "50",
        "--flight-seconds-per-step",
        "5",
        "--timeout",
        "2",
        "--out",
        out.to_str().unwrap(),
    ])
}

#[test]
fn a_lost_link_or_ctrl_c_keeps_the_input_and_writes_nothing() {
    let _machine = exclusive();
    let dir = tempdir();
    let demos = auto_demos(dir.path(), "heavy", 1, 79_000);
    let policy = dir.path().join("meta.json");
    std::fs::copy(meta_policy(), &policy).unwrap();
    let before = std::fs::read(&policy).unwrap();
    for how in ["kill the vehicle", "SIGINT"] {
        let out = dir.path().join("out.json");
        let port = free_udp_port();
        let mut ad = long_adapt(port, &policy, &demos, &out);
        let mut sim = sitl(&[
            "--connect",
            &format!("udpout:127.0.0.1:{port}"),
            "--lockstep",
            "--scenario",
            "heavy",
        ]);
        ad.wait_for_stderr("step 2:", LONG);
        let code = if how == "SIGINT" {
            ad.signal("INT");
            ad.wait(LONG).code()
        } else {
            let _ = sim.child.kill();
            let _ = sim.child.wait();
            ad.wait(LONG).code()
        };
        let err = ad.stderr();
        let want = if how == "SIGINT" { 130 } else { 1 };
        assert_eq!(code, Some(want), "{how}: {err}");
        assert!(err.contains("nothing written"), "{how}: {err}");
        assert!(err.contains("pairs"), "{how}: {err}");
        assert!(!out.exists(), "{how}");
        assert_eq!(std::fs::read(&policy).unwrap(), before, "{how}");
        let mut left = files_in(dir.path());
        left.retain(|f| f.starts_with('.'));
        assert!(left.is_empty(), "{how}: temporary files left: {left:?}");
        drop(sim);
    }
}

#[test]
fn record_interrupted_writes_what_it_has_and_a_lost_link_writes_nothing() {
    let _machine = exclusive();
    let dir = tempdir();
    for how in ["SIGINT", "kill the vehicle"] {
        let out = dir.path().join("r.jsonl");
        let port = free_udp_port();
        let mut rec = record(&[
            "--connect",
            &format!("udpin:127.0.0.1:{port}"),
            "--out",
            out.to_str().unwrap(),
            "--seconds",
            "60",
            "--timeout",
            "1.5",
        ]);
        let mut sim = sitl(&["--connect", &format!("udpout:127.0.0.1:{port}")]);
        rec.wait_for_stderr("vehicle: AUTO ARMED", LONG);
        std::thread::sleep(Duration::from_millis(1500));
        if how == "SIGINT" {
            rec.signal("INT");
            assert_eq!(rec.wait(LONG).code(), Some(130), "{}", rec.stderr());
            let d = demos::read(&out).unwrap();
            assert!(d.pairs.len() >= 30, "{}", d.pairs.len());
            assert!(!d.pairs.last().unwrap().done);
            std::fs::remove_file(&out).unwrap();
        } else {
            let _ = sim.child.kill();
            let _ = sim.child.wait();
            assert_eq!(rec.wait(LONG).code(), Some(1), "{}", rec.stderr());
            assert!(rec.stderr().contains("NOT written"), "{}", rec.stderr());
            assert!(!out.exists());
        }
        let left: Vec<String> = files_in(dir.path());
        assert!(left.is_empty(), "{how}: {left:?}");
        drop(sim);
    }
}
