//! The task's progression in flight, apart from the phase machine and the controllers: the
//! task context the observation is built from (racing's next gate, stabilize's z_d, track's
//! v_d), the operator's changes to it (task switch, `race --gate`, `vel`, `height`), where a
//! race starts from (the line-up pose), gate passes judged from one tick's position to the
//! next, and the track task's reference walk. Pure: events come back to the pilot, which logs
//! them and keeps the metrics.

use crate::tasks::reference::{ReferenceLimits, VelocityReference};
use crate::tasks::{self, Crossing, TaskContext, TaskKind, Track};
use nalgebra::Vector3;
use rand::rngs::StdRng;
use rand::SeedableRng;
use std::sync::Arc;

/// Line-ups away from the start box end this far before the next gate on its centre line, m
/// (inside the training starts' `racing.track_start_distance_m`, [1.5, 4]).
pub const LINEUP_DISTANCE_M: f64 = 3.0;

/// The reference walk's accelerations and step (`tasks::reference`), as flown in `fly`.
const WALK_ACCEL_XY: f64 = 2.0;
const WALK_ACCEL_Z: f64 = 1.0;
const WALK_STEP: f64 = 2.0;
/// The walk stays this close to z_d, m.
const WALK_Z_SPAN_M: f64 = 1.0;

/// A racing gate the vehicle went through (or into) this tick; `gate` is 0-based.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GateEvent {
    /// Through the opening, `error` m from its centre.
    Pass { gate: usize, error: f64 },
    /// Into the frame.
    Frame { gate: usize },
}

/// A fresh context for `kind`.
pub fn context_for(kind: TaskKind, track: &Arc<Track>, z_d: f64, v_d: Vector3<f64>) -> TaskContext {
    match kind {
        TaskKind::Racing => TaskContext::racing(track.clone()),
        TaskKind::Stabilize => TaskContext::Stabilize { z_d },
        TaskKind::Track => TaskContext::Track { v_d },
    }
}

/// The task being flown and what moves it on.
pub struct TaskRunner {
    track: Arc<Track>,
    context: TaskContext,
    /// Reference generator of the track task (`None` when the operator set v_d).
    reference: Option<VelocityReference>,
    /// The operator's v_d (`vel`), kept across task switches; `None`: the configured walk.
    operator_v_d: Option<Vector3<f64>>,
    /// Racing's first gate at the next task start (the operator's `race --gate`), 0-based.
    race_from: usize,
    rng: StdRng,
    z_d: f64,
    /// The position at the last flown tick (a gate pass is judged from it to the next).
    prev_p: Option<Vector3<f64>>,
}

impl TaskRunner {
    pub fn new(kind: TaskKind, track: Arc<Track>, seed: u64) -> Self {
        Self {
            context: context_for(kind, &track, 0.0, Vector3::zeros()),
            track,
            reference: None,
            operator_v_d: None,
            race_from: 0,
            rng: StdRng::seed_from_u64(seed),
            z_d: 0.0,
            prev_p: None,
        }
    }

    pub fn kind(&self) -> TaskKind {
        self.context.kind()
    }

    pub fn context(&self) -> &TaskContext {
        &self.context
    }

    pub fn track(&self) -> &Arc<Track> {
        &self.track
    }

    /// Stabilize's target height, m.
    pub fn z_d(&self) -> f64 {
        self.z_d
    }

    /// The track task's v_d now (zero for the others).
    pub fn v_d(&self) -> Vector3<f64> {
        match &self.context {
            TaskContext::Track { v_d } => *v_d,
            _ => Vector3::zeros(),
        }
    }

    /// Racing's next gate, 1-based (0 for the other tasks).
    pub fn next_gate_number(&self) -> u16 {
        match &self.context {
            TaskContext::Racing(rc) => (rc.next + 1) as u16,
            _ => 0,
        }
    }

    /// Racing has flown `laps` laps (0: no lap limit, never).
    pub fn laps_done(&self, laps: u32) -> bool {
        matches!(&self.context, TaskContext::Racing(rc) if laps > 0 && rc.laps() >= laps)
    }

    /// The observation of `s` for this context, as the policy sees it (the one builder).
    pub fn observe(&self, s: &crate::physics::QuadState, a_prev: &[f32; 4], obs: &mut [f32]) {
        tasks::observe(&self.context, s, a_prev, obs);
    }

    /// Stabilize's height for the contexts started from now on (set at takeoff).
    pub fn set_base_height(&mut self, z_d: f64) {
        self.z_d = z_d;
    }

    /// The operator's `height`: from now on, and in a stabilize context now.
    pub fn set_height(&mut self, z: f64) {
        self.z_d = z;
        if let TaskContext::Stabilize { z_d } = &mut self.context {
            *z_d = z;
        }
    }

    /// The operator's `vel`: it replaces the reference walk, now and in later track tasks.
    pub fn set_velocity(&mut self, v: Vector3<f64>) {
        self.reference = None;
        self.operator_v_d = Some(v);
        if let TaskContext::Track { v_d } = &mut self.context {
            *v_d = v;
        }
    }

    /// The operator's task switch (racing from gate `gate`, 0-based): a fresh context now.
    pub fn switch(&mut self, kind: TaskKind, gate: usize) {
        self.race_from = gate;
        self.context = context_for(kind, &self.track, self.z_d, self.v_d());
    }

    /// Racing: where and facing where the task starts, as racing training episodes do: from
    /// inside the track's start box facing gate 0 when gate 0 is next, else on the next gate's
    /// centre line [`LINEUP_DISTANCE_M`] before it, facing through it. Other tasks: none.
    pub fn lineup_pose(&self, p: &Vector3<f64>) -> Option<(Vector3<f64>, f64)> {
        let tr = &self.track;
        if self.kind() != TaskKind::Racing || tr.gates.is_empty() {
            return None;
        }
        let k = self.race_from % tr.len();
        if k == 0 && tr.in_start_box(p) {
            return Some((*p, tr.heading_to_gate(0, p)));
        }
        Some(tr.centre_line_start(k, LINEUP_DISTANCE_M))
    }

    /// The task starts at position `p`: a fresh context (racing from the chosen gate, track
    /// on the operator's v_d or a reference walk at `track_speed_mps` [xy, z] from `p`).
    pub fn start(&mut self, p: &Vector3<f64>, track_speed_mps: [f64; 2]) {
        let kind = self.kind();
        let v_d = self.operator_v_d.unwrap_or_else(Vector3::zeros);
        self.context = context_for(kind, &self.track, self.z_d, v_d);
        if let TaskContext::Racing(rc) = &mut self.context {
            rc.next = self.race_from % rc.track.len().max(1);
        }
        self.race_from = 0;
        if kind == TaskKind::Track {
            let [xy, z] = track_speed_mps;
            let walk = self.operator_v_d.is_none() && (xy > 0.0 || z > 0.0);
            let z_range = [self.z_d - WALK_Z_SPAN_M, self.z_d + WALK_Z_SPAN_M];
            self.reference = walk.then(|| {
                VelocityReference::new(
                    ReferenceLimits {
                        speed_xy: xy,
                        speed_z: z,
                        accel_xy: WALK_ACCEL_XY,
                        accel_z: WALK_ACCEL_Z,
                        walk: WALK_STEP,
                        z_range,
                    },
                    *p,
                )
            });
        }
    }

    /// One tick of the task flying at `p`: racing judges the gate from the last flown tick's
    /// position to `p`; track steps its reference walk by `period`.
    pub fn advance(&mut self, p: &Vector3<f64>, period: f64) -> Option<GateEvent> {
        match &mut self.context {
            TaskContext::Racing(rc) => {
                let p0 = self.prev_p?;
                let n = rc.track.len();
                if n == 0 {
                    return None;
                }
                let k = rc.next % n;
                let gate = rc.track.gates.get(k)?;
                match gate.crossing(&p0, p) {
                    Crossing::Pass { error, .. } => {
                        rc.next = rc.track.after(k);
                        rc.passed += 1;
                        Some(GateEvent::Pass { gate: k, error })
                    }
                    Crossing::Frame { .. } => Some(GateEvent::Frame { gate: k }),
                    Crossing::None => None,
                }
            }
            TaskContext::Track { v_d } => {
                if let Some(r) = &mut self.reference {
                    r.step(period, &mut self.rng);
                    *v_d = r.v;
                }
                None
            }
            TaskContext::Stabilize { .. } => None,
        }
    }

    /// A tick was flown at `p` (the next gate judgement starts from it).
    pub fn flown_at(&mut self, p: Vector3<f64>) {
        self.prev_p = Some(p);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::track::Gate;

    /// Two gates facing +x at x = 5 and x = 10, the start box around the origin.
    fn track() -> Arc<Track> {
        Arc::new(Track {
            name: "test".into(),
            gates: vec![
                Gate::new(Vector3::new(5.0, 0.0, 2.0), 0.0, 1.5, 2.1),
                Gate::new(Vector3::new(10.0, 0.0, 2.0), 0.0, 1.5, 2.1),
            ],
            start_centre: Vector3::new(0.0, 0.0, 1.0),
            start_half_extent: Vector3::new(1.0, 1.0, 1.0),
            arena_min: Vector3::new(-20.0, -20.0, 0.0),
            arena_max: Vector3::new(20.0, 20.0, 10.0),
        })
    }

    #[test]
    fn a_pass_moves_the_next_gate_on_and_needs_a_previous_position() {
        let mut r = TaskRunner::new(TaskKind::Racing, track(), 1);
        r.start(&Vector3::zeros(), [0.0; 2]);
        assert_eq!(r.next_gate_number(), 1);
        // No previous position: nothing is judged.
        assert_eq!(r.advance(&Vector3::new(5.1, 0.0, 2.0), 0.02), None);
        r.flown_at(Vector3::new(4.9, 0.0, 2.0));
        match r.advance(&Vector3::new(5.1, 0.1, 2.0), 0.02) {
            Some(GateEvent::Pass { gate: 0, error }) => assert!((error - 0.05).abs() < 1e-9),
            other => panic!("expected a pass of gate 0, got {other:?}"),
        }
        assert_eq!(r.next_gate_number(), 2);
        assert!(!r.laps_done(1));
        r.flown_at(Vector3::new(9.9, 0.0, 2.0));
        assert!(matches!(
            r.advance(&Vector3::new(10.1, 0.0, 2.0), 0.02),
            Some(GateEvent::Pass { gate: 1, .. })
        ));
        assert!(r.laps_done(1));
        assert!(!r.laps_done(0), "no lap limit");
        assert_eq!(r.next_gate_number(), 1);
    }

    #[test]
    fn racing_lines_up_in_the_start_box_or_before_the_chosen_gate() {
        let mut r = TaskRunner::new(TaskKind::Racing, track(), 1);
        let inside = Vector3::new(0.5, 0.0, 1.0);
        let (p, heading) = r.lineup_pose(&inside).unwrap();
        assert_eq!(p, inside);
        assert!(heading.abs() < 1e-9, "gate 1 is straight ahead");
        let (p, _) = r.lineup_pose(&Vector3::new(8.0, 0.0, 2.0)).unwrap();
        assert!((p - Vector3::new(2.0, 0.0, 2.0)).norm() < 1e-9);
        r.switch(TaskKind::Racing, 1);
        let (p, heading) = r.lineup_pose(&inside).unwrap();
        assert!((p - Vector3::new(7.0, 0.0, 2.0)).norm() < 1e-9);
        assert!(heading.abs() < 1e-9);
        r.start(&inside, [0.0; 2]);
        assert_eq!(
            r.next_gate_number(),
            2,
            "the race starts at the chosen gate"
        );
        let (p, _) = r.lineup_pose(&inside).unwrap();
        assert_eq!(p, inside, "the choice holds for one start only");
        r.switch(TaskKind::Stabilize, 0);
        assert_eq!(r.lineup_pose(&inside), None);
    }

    #[test]
    fn operator_velocity_replaces_the_walk_and_height_sets_z_d() {
        let mut r = TaskRunner::new(TaskKind::Track, track(), 1);
        r.set_base_height(2.0);
        r.start(&Vector3::new(0.0, 0.0, 2.0), [1.0, 0.5]);
        for _ in 0..100 {
            r.advance(&Vector3::zeros(), 0.02);
        }
        assert!(r.v_d().norm() > 0.0, "the reference walk moves v_d");
        let v = Vector3::new(1.0, -1.0, 0.0);
        r.set_velocity(v);
        assert_eq!(r.v_d(), v);
        r.advance(&Vector3::zeros(), 0.02);
        assert_eq!(r.v_d(), v, "no walk once the operator set v_d");
        r.switch(TaskKind::Stabilize, 0);
        assert_eq!(r.context(), &TaskContext::Stabilize { z_d: 2.0 });
        r.set_height(3.0);
        assert_eq!(r.context(), &TaskContext::Stabilize { z_d: 3.0 });
        r.switch(TaskKind::Track, 0);
        r.start(&Vector3::zeros(), [1.0, 0.5]);
        assert_eq!(r.v_d(), v, "the operator's v_d is kept across switches");
    }

    #[test]
    fn the_walk_is_seeded() {
        let walk = |seed| {
            let mut r = TaskRunner::new(TaskKind::Track, track(), seed);
            r.start(&Vector3::zeros(), [1.0, 0.5]);
            for _ in 0..50 {
                r.advance(&Vector3::zeros(), 0.02);
            }
            r.v_d()
        };
        assert_eq!(walk(7), walk(7));
    }
}
