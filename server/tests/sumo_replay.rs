//! The SUMO reference: our IDM follower replays `tests/data/sumo/idm_follow_brake8.csv`
//! (Eclipse SUMO 1.28.0, IDM defaults, dt 0.2 s, a leader braking at 8 m/s² to a stop) to within
//! floating-point rounding, brake lights included; and the check is sharp enough to fail.

use junction::scenario::BrakeLightSpec;
use junction::scenario::IdmParams;
use junction::study::car_following::{read_trajectory, replay, ReplayParams, ReplayReport, Row};

fn reference_text() -> String {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/data/sumo/idm_follow_brake8.csv");
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("cannot read {path}: {e}"))
}

fn reference() -> Vec<Row> {
    read_trajectory(&reference_text()).expect("the reference CSV parses")
}

/// SUMO's defaults: the follower's desired speed is the 13.4 m/s lane limit (speedFactor 1),
/// the leader is 5 m long, and the brake-light rule is SUMO's.
fn sumo_defaults() -> ReplayParams {
    ReplayParams {
        idm: IdmParams::default(),
        v0: 13.4,
        leader_length: 5.0,
        brake_light: BrakeLightSpec { base: 0.05, per_speed: 0.005, when_stopped: true },
    }
}

fn run(p: &ReplayParams) -> ReplayReport {
    replay(&reference(), p).expect("the reference replays")
}

#[test]
fn reference_file_is_what_the_fixture_readme_describes() {
    let rows = reference();
    assert_eq!(rows.len(), 99, "99 recorded steps (t = 0.2 .. 19.8 s)");
    assert!((rows[0].t - 0.2).abs() < 1e-12);
    assert_eq!((rows[0].leader_pos, rows[0].leader_speed), (100.0, 13.4));
    assert_eq!((rows[0].follower_pos, rows[0].follower_speed), (60.0, 13.4));
    // The leader stops; the follower's brake light is on for part of the run and off before.
    assert_eq!(rows.last().unwrap().leader_speed, 0.0);
    let lit = rows.iter().filter(|r| r.brakelight == Some(true)).count();
    assert!(lit > 30 && lit < rows.len() - 10, "brake light on in {lit} rows");
}

#[test]
fn sumo_defaults_reproduce_the_recorded_follower_to_rounding() {
    let r = run(&sumo_defaults());
    assert_eq!(r.steps, 98);
    assert!((r.dt - 0.2).abs() < 1e-9, "dt {}", r.dt);
    assert!(r.max_position_error <= 1e-9, "max |position error| {:e} m", r.max_position_error);
    assert!(r.max_speed_error <= 1e-9, "max |speed error| {:e} m/s", r.max_speed_error);
    assert_eq!(r.brakelight_mismatches, Some(0));
}

#[test]
fn a_wrong_headway_is_detected() {
    let mut p = sumo_defaults();
    p.idm.tau = 1.2;
    let r = run(&p);
    assert!(
        r.max_position_error > 1e-3 && r.max_speed_error > 1e-3,
        "tau 1.2 should not reproduce SUMO's tau 1.0: {r:?}"
    );
}

#[test]
fn other_wrong_parameters_are_detected() {
    let base = sumo_defaults();
    let wrong: [(&str, ReplayParams); 6] = [
        ("accel 3.0", ReplayParams { idm: IdmParams { accel: 3.0, ..base.idm }, ..base }),
        ("decel 3.5", ReplayParams { idm: IdmParams { decel: 3.5, ..base.idm }, ..base }),
        ("min_gap 2.0", ReplayParams { idm: IdmParams { min_gap: 2.0, ..base.idm }, ..base }),
        (
            "stepping 0.05 (4 sub-steps)",
            ReplayParams { idm: IdmParams { stepping: 0.05, ..base.idm }, ..base },
        ),
        ("v0 14", ReplayParams { v0: 14.0, ..base }),
        ("leader length 4.5", ReplayParams { leader_length: 4.5, ..base }),
    ];
    for (what, p) in wrong {
        let r = run(&p);
        assert!(r.max_position_error.max(r.max_speed_error) > 1e-4, "{what} went unnoticed: {r:?}");
    }
}

#[test]
fn a_wrong_brake_light_rule_is_detected() {
    let mut p = sumo_defaults();
    p.brake_light.base = 0.5;
    assert!(run(&p).brakelight_mismatches.unwrap() > 0, "a 10× threshold should miss some brake lights");
    let mut p = sumo_defaults();
    p.brake_light.when_stopped = false;
    // The follower stands still for the last rows, where SUMO keeps its brake light on.
    assert!(run(&p).brakelight_mismatches.unwrap() > 0);
}

#[test]
fn the_follower_is_stepped_from_the_previous_state_not_the_recorded_one() {
    // Starting 1 cm behind must show up as a position error of about 1 cm: the replay runs
    // freely from the first row, it does not re-sync to the recording each row (which would
    // hide any model error). The larger gap lets the follower brake a little less, so the
    // error shrinks slowly, but not by half within the run.
    let mut rows = reference();
    rows[0].follower_pos -= 0.01;
    let r = replay(&rows, &sumo_defaults()).unwrap();
    assert!(r.max_position_error > 0.005 && r.max_position_error <= 0.01 + 1e-9, "{r:?}");
}

const HEADER: &str =
    "t,leader_pos,leader_speed,follower_pos,follower_speed,follower_accel,gap_net,brakelight";

fn format_error(text: &str) -> String {
    match read_trajectory(text) {
        Ok(rows) => panic!("expected an error, parsed {} rows", rows.len()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn a_malformed_number_names_its_line_and_column() {
    let text = format!("{HEADER}\n0.2,100,13.4,60,13.4,0,35,0\n0.4,102.68,fast,62.6,13.3,0,35,0\n");
    let msg = format_error(&text);
    assert!(msg.contains("line 3"), "{msg}");
    assert!(msg.contains("leader_speed"), "{msg}");
    assert!(msg.contains("fast"), "{msg}");
}

#[test]
fn line_numbers_count_blank_lines_as_in_the_file() {
    let text = format!("{HEADER}\n0.2,100,13.4,60,13.4,0,35,0\n\n0.4,102.68,13.4,62.6,x,0,35,0\n");
    let msg = format_error(&text);
    assert!(msg.contains("line 4") && msg.contains("follower_speed"), "{msg}");
}

#[test]
fn a_short_row_names_its_line() {
    let text = format!("{HEADER}\n0.2,100,13.4,60,13.4,0,35,0\n0.4,102.68,13.4\n");
    let msg = format_error(&text);
    assert!(msg.contains("line 3"), "{msg}");
}

#[test]
fn a_non_finite_number_is_rejected() {
    let text = format!("{HEADER}\n0.2,100,13.4,60,13.4,0,35,0\n0.4,inf,13.4,62.6,13.3,0,35,0\n");
    let msg = format_error(&text);
    assert!(msg.contains("line 3") && msg.contains("leader_pos"), "{msg}");
}

#[test]
fn a_missing_column_is_named() {
    let msg = format_error("t,leader_pos,leader_speed,follower_pos\n0.2,1,2,3\n0.4,1,2,3\n");
    assert!(msg.contains("follower_speed"), "{msg}");
    assert!(format_error("").contains("empty"));
}

#[test]
fn columns_are_found_by_name_and_brakelight_is_optional() {
    let text = "follower_speed,follower_pos,leader_speed,leader_pos,t\n13.4,60,13.4,100,0.2\n13.4,62.68,13.4,102.68,0.4\n";
    let rows = read_trajectory(text).unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[1].leader_pos, 102.68);
    assert_eq!(rows[1].t, 0.4);
    assert_eq!(rows[0].brakelight, None);
    assert_eq!(replay(&rows, &sumo_defaults()).unwrap().brakelight_mismatches, None);
}

#[test]
fn uneven_or_decreasing_time_is_rejected_by_replay() {
    let uneven = format!(
        "{HEADER}\n0.2,100,13.4,60,13.4,0,35,0\n0.4,102,13.4,62,13.4,0,35,0\n0.7,104,13.4,64,13.4,0,35,0\n"
    );
    let e = replay(&read_trajectory(&uneven).unwrap(), &sumo_defaults()).unwrap_err().to_string();
    assert!(e.contains("uneven") && e.contains("0.7"), "{e}");
    let back = format!("{HEADER}\n0.4,100,13.4,60,13.4,0,35,0\n0.2,102,13.4,62,13.4,0,35,0\n");
    assert!(replay(&read_trajectory(&back).unwrap(), &sumo_defaults()).is_err());
    let one_row = format!("{HEADER}\n0.2,100,13.4,60,13.4,0,35,0\n");
    assert!(format_error(&one_row).contains("two rows"));
}

#[test]
fn the_command_line_passes_on_the_reference_and_fails_with_a_wrong_parameter() {
    let csv = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/data/sumo/idm_follow_brake8.csv");
    let run = |extra: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_junction"))
            .args(["validate-car-following", "--trajectory", csv])
            .args(extra)
            .output()
            .expect("the junction binary runs")
    };
    let ok = run(&[]);
    let out = String::from_utf8_lossy(&ok.stdout);
    assert!(ok.status.success(), "{out}{}", String::from_utf8_lossy(&ok.stderr));
    assert!(out.contains("PASS"), "{out}");
    let bad = run(&["--tau", "1.2"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stdout).contains("FAIL"));
}
