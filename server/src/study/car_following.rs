//! Replays a recorded leader trajectory and runs our IDM follower beside the recorded one
//! (`junction validate-car-following`).

use crate::scenario::BrakeLightSpec;
use crate::scenario::IdmParams;
use crate::world::idm::{Idm, Leader};
use crate::world::traffic::brakes;

/// Why a recorded trajectory could not be read.
#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why it could not be read.
        source: std::io::Error,
    },
    /// A line is malformed; the message names it.
    #[error("{0}")]
    Format(String),
}

/// One recorded step (columns of `tests/data/sumo/*.csv`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row {
    /// Time, s.
    pub t: f64,
    /// Leader's front position, m.
    pub leader_pos: f64,
    /// Leader's speed, m/s.
    pub leader_speed: f64,
    /// Follower's front position, m.
    pub follower_pos: f64,
    /// Follower's speed, m/s.
    pub follower_speed: f64,
    /// The follower's brake light, where the recording has the column.
    pub brakelight: Option<bool>,
}

/// Reads a CSV with a header naming at least t, leader_pos, leader_speed, follower_pos,
/// follower_speed (brakelight optional). Every problem names the line.
pub fn read_trajectory(text: &str) -> Result<Vec<Row>, TrajectoryError> {
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let (_, header) = lines.next().ok_or_else(|| TrajectoryError::Format("empty file".into()))?;
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    let col = |name: &str| {
        cols.iter()
            .position(|c| *c == name)
            .ok_or_else(|| TrajectoryError::Format(format!("header lacks column '{name}' (has: {header})")))
    };
    let (ct, clp, cls, cfp, cfs) =
        (col("t")?, col("leader_pos")?, col("leader_speed")?, col("follower_pos")?, col("follower_speed")?);
    let cbl = col("brakelight").ok();
    let mut rows = Vec::new();
    for (n, line) in lines {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let num = |c: usize| -> Result<f64, TrajectoryError> {
            let f = fields.get(c).ok_or_else(|| {
                TrajectoryError::Format(format!(
                    "line {}: {} fields, expected {}",
                    n + 1,
                    fields.len(),
                    cols.len()
                ))
            })?;
            f.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| {
                TrajectoryError::Format(format!(
                    "line {}: '{f}' in column '{}' is not a number",
                    n + 1,
                    cols[c]
                ))
            })
        };
        rows.push(Row {
            t: num(ct)?,
            leader_pos: num(clp)?,
            leader_speed: num(cls)?,
            follower_pos: num(cfp)?,
            follower_speed: num(cfs)?,
            brakelight: match cbl {
                Some(c) => Some(num(c)? != 0.0),
                None => None,
            },
        });
    }
    if rows.len() < 2 {
        return Err(TrajectoryError::Format("need at least two rows".into()));
    }
    Ok(rows)
}

/// The follower's car-following model, as in a scenario.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplayParams {
    /// Car-following parameters of the follower.
    pub idm: IdmParams,
    /// The follower's desired speed (lane limit × speed factor), m/s.
    pub v0: f64,
    /// The leader's length, m (the gap is measured to its rear).
    pub leader_length: f64,
    /// When the follower counts as braking (compared with the recording's brake light).
    pub brake_light: BrakeLightSpec,
}

/// How closely the replay followed the recording.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ReplayReport {
    /// Steps replayed.
    pub steps: usize,
    /// The recording's step, s.
    pub dt: f64,
    /// Largest follower position error against the recording, m.
    pub max_position_error: f64,
    /// Largest follower speed error against the recording, m/s.
    pub max_speed_error: f64,
    /// Steps whose brake light differs from the recording (if it has the column).
    pub brakelight_mismatches: Option<usize>,
}

/// Runs the follower from the first row's state against the recorded leader.
pub fn replay(rows: &[Row], p: &ReplayParams) -> Result<ReplayReport, TrajectoryError> {
    let dt = rows[1].t - rows[0].t;
    if dt.is_nan() || dt <= 0.0 {
        return Err(TrajectoryError::Format(format!(
            "time does not increase: {} then {}",
            rows[0].t, rows[1].t
        )));
    }
    for w in rows.windows(2) {
        if ((w[1].t - w[0].t) - dt).abs() > 1e-6 {
            return Err(TrajectoryError::Format(format!("uneven time step at t = {}", w[1].t)));
        }
    }
    let idm = Idm::new(p.idm, dt);
    let (mut pos, mut speed) = (rows[0].follower_pos, rows[0].follower_speed);
    let (mut max_pos, mut max_speed) = (0.0f64, 0.0f64);
    let mut mismatches = rows[0].brakelight.map(|_| 0);
    for w in rows.windows(2) {
        let (prev, now) = (&w[0], &w[1]);
        let leader = Leader { gap: prev.leader_pos - p.leader_length - pos, speed: prev.leader_speed };
        let v = idm.step(speed, p.v0, Some(leader), 0.0);
        let light = brakes(&p.brake_light, dt, speed, v);
        speed = v;
        pos += v * dt;
        max_pos = max_pos.max((pos - now.follower_pos).abs());
        max_speed = max_speed.max((speed - now.follower_speed).abs());
        if let (Some(m), Some(rec)) = (mismatches.as_mut(), now.brakelight) {
            *m += (rec != light) as usize;
        }
    }
    Ok(ReplayReport {
        steps: rows.len() - 1,
        dt,
        max_position_error: max_pos,
        max_speed_error: max_speed,
        brakelight_mismatches: mismatches,
    })
}
