//! The emulator's deterministic part: one simulated flight controller and vehicle, advanced in
//! control periods, taking decoded frames in and putting messages to send out. No sockets and
//! no clocks here — the server decides when a step happens — so a seed and the sequence of
//! incoming frames fix every byte of the truth log.
//!
//! Besides the autopilot's commands (arming, modes, parameters: [`super::autopilot`]) the core
//! answers what concerns its streams and clock: MAV_CMD_SET_MESSAGE_INTERVAL (511),
//! MAV_CMD_GET_MESSAGE_INTERVAL (510), MAV_CMD_REQUEST_MESSAGE (512) and TIMESYNC requests,
//! and, as ArduPilot, REQUEST_DATA_STREAM (66, no answer) and the EKF's position delay.
//!
//! Random draws come from separate seeded streams (uplink loss, downlink loss, wall-clock
//! status messages, sensor noise, gusts), so heartbeats sent on the wall clock while lockstep
//! waits can never shift the draws that shape the flight.

use super::autopilot::{Autopilot, AutopilotConfig};
use super::messages;
use super::settings::{ClockMode, SitlConfig, SitlRateLoop};
use super::streams::{realtime_step, StreamKind, Streams};
use super::vehicle::{EmulatedVehicle, VehicleEvent};
use crate::link::codec::Frame;
use crate::link::mavlink::{state, status};
use crate::link::thrust_curve::ThrustCurve;
use crate::link::vicon::{self, ViconObject};
use crate::physics::sensors::SensorModel;
use crate::physics::{Command, QuadrotorFile, RateLoopKind};
use mavlink::dialects::common::{
    MavCmd, MavEstimatorType, MavMessage, MavResult, MavSeverity, AUTOPILOT_VERSION_DATA,
    SET_ATTITUDE_TARGET_DATA,
};
use mavlink::MessageData;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::collections::VecDeque;
use std::io::Write;

/// Counters the server reports and SYS_STATUS carries.
#[derive(Debug, Clone, Default)]
pub struct CoreStats {
    pub frames_in: u64,
    pub setpoints: u64,
    pub dropped_uplink: u64,
    pub dropped_downlink: u64,
    pub sent_downlink: u64,
    pub bad_frames: u64,
}

/// What the server must do after a frame was taken in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Intake {
    /// A SET_ATTITUDE_TARGET (kept or lost): in lockstep, advance one step.
    Setpoint,
    Other,
}

pub struct SitlCore {
    pub cfg: SitlConfig,
    /// One step of simulated time, s: the control period in lockstep, a fraction of it in
    /// realtime ([`realtime_step`]).
    pub dt: f64,
    /// The control period (`action.control_rate_hz` of the vehicle file), s.
    pub control_dt: f64,
    pub t: f64,
    pub steps: u64,
    pub vehicle: EmulatedVehicle,
    pub autopilot: Autopilot,
    sensors: SensorModel,
    gravity: f64,
    streams: Streams,
    /// This step's due streams (kept to reuse its allocation).
    due: Vec<StreamKind>,
    /// ESTIMATOR_STATUS accuracy, m: the position noise when sensor noise is on.
    est_accuracy_m: f64,
    rng_up: StdRng,
    rng_down: StdRng,
    rng_wall: StdRng,
    /// Downlink jitter's own stream, so a jitter setting shifts no other draw.
    rng_jitter: StdRng,
    uplink: VecDeque<(f64, SET_ATTITUDE_TARGET_DATA)>,
    downlink: VecDeque<(f64, MavMessage)>,
    vehicle_events: Vec<VehicleEvent>,
    log: Option<Box<dyn Write + Send>>,
    vicon_next_t: f64,
    vicon_frame: u32,
    last_cmd: Command<f64>,
    /// What the autopilot's estimator believes now (noise and latency of `[sensors]`).
    est: crate::physics::QuadState,
    pub stats: CoreStats,
    /// Hover throttle of the emulated vehicle on its own thrust curve.
    pub hover_throttle: f64,
}

/// Messages and datagrams produced by one call.
#[derive(Debug, Default)]
pub struct Outbox {
    pub mavlink: Vec<MavMessage>,
    pub vicon: Option<Vec<u8>>,
}

impl SitlCore {
    pub fn new(cfg: SitlConfig, vehicle_file: &QuadrotorFile) -> Self {
        let nominal = vehicle_file.params();
        let control_dt = vehicle_file.control_dt();
        let dt = match cfg.clock {
            ClockMode::Lockstep => control_dt,
            ClockMode::Realtime => realtime_step(control_dt, nominal.substep),
        };
        let vehicle = EmulatedVehicle::new(
            &nominal,
            &cfg.faults,
            &cfg.ground,
            cfg.start_xy_m,
            cfg.start_yaw_deg.to_radians(),
            cfg.seed,
        );
        let factor = match cfg.profile {
            crate::link::mavlink::modes::AutopilotKind::Px4 => cfg.thrust_model_factor,
            // ArduCopter linearises thrust itself (MOT_THST_EXPO).
            crate::link::mavlink::modes::AutopilotKind::Ardupilot => 0.0,
        };
        let curve = ThrustCurve::new(vehicle.thrust_max(), factor);
        let hover_throttle = curve.throttle(vehicle.hover_thrust());
        let autopilot = Autopilot::new(AutopilotConfig {
            kind: cfg.profile,
            system_id: cfg.system_id,
            component_id: cfg.component_id,
            px4: cfg.px4.clone(),
            ardupilot: cfg.ardupilot.clone(),
            land_detect_s: cfg.ground.land_detect_s,
            thrust_curve: curve,
            mass: vehicle.params().mass,
            gravity: vehicle.params().gravity,
            thrust_max: vehicle.thrust_max(),
            hover_throttle,
            param_overrides: cfg.param_overrides.clone(),
        });
        let mut sensor_cfg = vehicle_file.sensors.clone();
        sensor_cfg.noise = cfg.faults.sensor_noise;
        let streams = Streams::new(&cfg.rates, cfg.profile);
        let est_accuracy_m = if sensor_cfg.noise {
            sensor_cfg.position_std_m
        } else {
            0.0
        };
        let seed = cfg.seed;
        Self {
            dt,
            control_dt,
            t: 0.0,
            steps: 0,
            gravity: nominal.gravity,
            sensors: SensorModel::new(sensor_cfg, seed ^ 0x5345_4e53),
            streams,
            due: Vec::with_capacity(StreamKind::ALL.len()),
            est_accuracy_m,
            rng_up: StdRng::seed_from_u64(seed ^ 0x5550),
            rng_down: StdRng::seed_from_u64(seed ^ 0x444f_574e),
            rng_wall: StdRng::seed_from_u64(seed ^ 0x5741_4c4c),
            rng_jitter: StdRng::seed_from_u64(seed ^ 0x4a49_5454),
            uplink: VecDeque::with_capacity(64),
            downlink: VecDeque::with_capacity(256),
            vehicle_events: Vec::with_capacity(8),
            log: None,
            vicon_next_t: 0.0,
            vicon_frame: 0,
            last_cmd: Command {
                thrust: 0.0,
                rates: [0.0; 3],
            },
            stats: CoreStats::default(),
            est: vehicle.state(),
            hover_throttle,
            vehicle,
            autopilot,
            cfg,
        }
    }

    /// Write the truth log (CSV, one row per step) to `w`.
    pub fn set_log(&mut self, mut w: Box<dyn Write + Send>) -> std::io::Result<()> {
        writeln!(
            w,
            "step,t,x,y,z,qw,qx,qy,qz,vx,vy,vz,wx,wy,wz,m0,m1,m2,m3,\
             cmd_thrust,cmd_wx,cmd_wy,cmd_wz,mode,armed,on_ground,crashed"
        )?;
        self.log = Some(w);
        Ok(())
    }

    pub fn flush_log(&mut self) -> std::io::Result<()> {
        match &mut self.log {
            Some(w) => w.flush(),
            None => Ok(()),
        }
    }

    fn lose(rng: &mut StdRng, p: f64) -> bool {
        p > 0.0 && rng.random::<f64>() < p
    }

    /// Take in one decoded frame at the current simulated time.
    pub fn intake(&mut self, frame: &Frame) -> Intake {
        self.stats.frames_in += 1;
        let lost = Self::lose(&mut self.rng_up, self.cfg.faults.loss_uplink);
        if let MavMessage::SET_ATTITUDE_TARGET(sp) = &frame.msg {
            self.stats.setpoints += 1;
            if lost {
                self.stats.dropped_uplink += 1;
            } else if self.cfg.faults.delay_uplink_s <= 0.0 && self.uplink.is_empty() {
                // Taken in the order it arrived, as PX4 does: a mode request right behind the
                // first setpoint (MAVSDK's offboard.start()) finds the stream alive.
                self.autopilot.on_setpoint(self.t, sp);
            } else {
                self.uplink
                    .push_back((self.t + self.cfg.faults.delay_uplink_s, sp.clone()));
            }
            return Intake::Setpoint;
        }
        if lost {
            self.stats.dropped_uplink += 1;
            return Intake::Other;
        }
        let (sys, comp) = (frame.header.system_id as u8, frame.header.component_id);
        let handled = match &frame.msg {
            MavMessage::COMMAND_LONG(c) if self.for_us(c.target_system, c.target_component) => {
                self.stream_command(c.command, [c.param1, c.param2], sys, comp)
            }
            MavMessage::COMMAND_INT(c) if self.for_us(c.target_system, c.target_component) => {
                self.stream_command(c.command, [c.param1, c.param2], sys, comp)
            }
            #[allow(deprecated)]
            MavMessage::REQUEST_DATA_STREAM(r)
                if self.ardupilot() && self.for_us(r.target_system, r.target_component) =>
            {
                // ArduPilot answers no REQUEST_DATA_STREAM (it is not a command).
                let start = r.start_stop != 0;
                let n =
                    self.streams
                        .request_group(r.req_stream_id, r.req_message_rate, start, self.t);
                self.autopilot.events.push(format!(
                    "REQUEST_DATA_STREAM {:?} at {} Hz{} ({n} emulated messages)",
                    r.req_stream_id,
                    r.req_message_rate,
                    if start { "" } else { ", stop" }
                ));
                true
            }
            MavMessage::TIMESYNC(ts) if self.for_us(ts.target_system, ts.target_component) => {
                if let Some(m) = messages::timesync_answer(ts, self.t, sys, comp) {
                    self.autopilot.out.push(m);
                }
                true
            }
            _ => false,
        };
        if handled {
            return Intake::Other;
        }
        let est = self.est;
        self.autopilot.handle(
            self.t,
            &frame.msg,
            frame.header.system_id as u8,
            frame.header.component_id,
            &est,
        );
        Intake::Other
    }

    fn ardupilot(&self) -> bool {
        self.cfg.profile == crate::link::mavlink::modes::AutopilotKind::Ardupilot
    }

    /// Addressed to the emulated autopilot: its system and component, or broadcast.
    fn for_us(&self, sys: u8, comp: u8) -> bool {
        (sys == self.cfg.system_id || sys == 0) && (comp == self.cfg.component_id || comp == 0)
    }

    /// The stream and message commands (PX4's answers), acknowledged; `false` for any other
    /// command (the autopilot's). GET_MESSAGE_INTERVAL is deprecated in the standard; PX4 still
    /// answers it.
    #[allow(deprecated)]
    fn stream_command(&mut self, command: MavCmd, p: [f32; 2], sys: u8, comp: u8) -> bool {
        // A message id in a float parameter: a whole, non-negative number (PX4 rounds).
        let id =
            (p[0].is_finite() && p[0] >= -0.5 && p[0] < 16_777_216.0).then(|| p[0].round() as u32);
        let stream_commands = [
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            MavCmd::MAV_CMD_GET_MESSAGE_INTERVAL,
            MavCmd::MAV_CMD_REQUEST_MESSAGE,
        ];
        if self.ardupilot() && !self.cfg.ardupilot.message_interval {
            // Firmware before ArduPilot 4.0: these commands are unknown to it.
            if !stream_commands.contains(&command) {
                return false;
            }
            self.autopilot
                .ack(command, MavResult::MAV_RESULT_UNSUPPORTED, sys, comp);
            return true;
        }
        let result = match command {
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                let r = id.map(|id| self.streams.set_interval(id, p[1], self.t));
                match r {
                    Some(Ok(())) => {
                        self.autopilot.events.push(format!(
                            "message {} interval {} us",
                            id.unwrap_or(0),
                            p[1]
                        ));
                        MavResult::MAV_RESULT_ACCEPTED
                    }
                    // ArduPilot: a message it has no ap_message for -> DENIED, with a text.
                    _ if self.ardupilot() => {
                        let text = format!("No ap_message for mavlink id ({})", id.unwrap_or(0));
                        self.autopilot
                            .statustext(MavSeverity::MAV_SEVERITY_INFO, &text);
                        MavResult::MAV_RESULT_DENIED
                    }
                    // PX4: no stream of that id (or HEARTBEAT) -> FAILED.
                    _ => MavResult::MAV_RESULT_FAILED,
                }
            }
            MavCmd::MAV_CMD_GET_MESSAGE_INTERVAL => {
                let id = id.unwrap_or(u32::MAX);
                let m = messages::message_interval(id, self.streams.interval_us(id));
                self.autopilot.out.push(m);
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_REQUEST_MESSAGE => match id.and_then(|id| self.requested(id)) {
                Some(m) => {
                    // The message first, then its ACK, as the recording shows.
                    self.autopilot.out.push(m);
                    MavResult::MAV_RESULT_ACCEPTED
                }
                // PX4: a message it cannot send -> DENIED.
                None => MavResult::MAV_RESULT_DENIED,
            },
            _ => return false,
        };
        self.autopilot.ack(command, result, sys, comp);
        true
    }

    /// The message MAV_CMD_REQUEST_MESSAGE asks for: AUTOPILOT_VERSION or any streamed message,
    /// built now.
    fn requested(&self, id: u32) -> Option<MavMessage> {
        if id == AUTOPILOT_VERSION_DATA::ID {
            return Some(messages::autopilot_version(
                self.cfg.system_id,
                self.cfg.profile,
            ));
        }
        let kind = StreamKind::from_message_id(id).filter(|k| self.streams.has(*k))?;
        if !self.available(kind) {
            return None;
        }
        let est = crate::physics::QuadState {
            t: self.t,
            ..self.est
        };
        Some(self.build(kind, &est))
    }

    /// Can the autopilot send `kind` now? ArduPilot has no LOCAL_POSITION_NED before its EKF
    /// has a position.
    fn available(&self, kind: StreamKind) -> bool {
        kind != StreamKind::LocalPositionNed || self.autopilot.has_position(self.t)
    }

    /// The streams' schedule (intervals as set by clients).
    pub fn streams(&self) -> &Streams {
        &self.streams
    }

    /// Messages the autopilot produced outside a step (command answers), through downlink loss.
    pub fn drain_responses(&mut self, out: &mut Outbox) {
        for m in self.autopilot.out.drain(..) {
            if Self::lose(&mut self.rng_down, self.cfg.faults.loss_downlink) {
                self.stats.dropped_downlink += 1;
            } else {
                out.mavlink.push(m);
            }
        }
    }

    /// Log lines the autopilot produced, for the server's logger.
    pub fn drain_events(&mut self) -> Vec<String> {
        std::mem::take(&mut self.autopilot.events)
    }

    /// Advance one control period and produce this step's telemetry.
    /// `[sitl] rate_loop = "px4"`: the vehicle flies PX4's PID with the gains the emulated
    /// PX4's MC_* / IMU_* parameters hold now (a PARAM_SET retunes it from this step on).
    fn fly_configured_rate_loop(&mut self) {
        if self.cfg.rate_loop != SitlRateLoop::Px4 {
            return;
        }
        let want = RateLoopKind::Px4(self.autopilot.px4_params().rate_pid.gains());
        if self.vehicle.quad.params.rate_loop != want {
            self.vehicle.quad.params.rate_loop = want;
        }
    }

    pub fn step(&mut self, out: &mut Outbox) {
        while let Some((release, _)) = self.uplink.front() {
            if *release > self.t + 1e-9 {
                break;
            }
            if let Some((_, sp)) = self.uplink.pop_front() {
                self.autopilot.on_setpoint(self.t, &sp);
            }
        }
        let est = self.est;
        let cmd = self.autopilot.control(self.t, self.dt, &est);
        self.last_cmd = cmd;
        self.fly_configured_rate_loop();
        self.vehicle_events.clear();
        self.vehicle.step(&cmd, self.dt, &mut self.vehicle_events);
        self.steps += 1;
        self.t = self.steps as f64 * self.dt;
        self.vehicle.quad.t = self.t;
        let truth = self.vehicle.state();
        self.est = self.sensors.observe(&truth);
        let events = std::mem::take(&mut self.vehicle_events);
        self.autopilot
            .after_step(self.t, self.vehicle.on_ground, &events);
        self.vehicle_events = events;
        self.write_log_row();
        self.telemetry(out);
    }

    fn write_log_row(&mut self) {
        let Some(w) = &mut self.log else { return };
        let b = &self.vehicle.quad.body;
        let c = &self.last_cmd;
        let ap = &self.autopilot;
        let r = writeln!(
            w,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            self.steps,
            self.t,
            b.p[0],
            b.p[1],
            b.p[2],
            b.q[0],
            b.q[1],
            b.q[2],
            b.q[3],
            b.v[0],
            b.v[1],
            b.v[2],
            b.w[0],
            b.w[1],
            b.w[2],
            b.motors[0],
            b.motors[1],
            b.motors[2],
            b.motors[3],
            c.thrust,
            c.rates[0],
            c.rates[1],
            c.rates[2],
            ap.mode.name(),
            ap.armed as u8,
            self.vehicle.on_ground as u8,
            self.vehicle.crashed as u8
        );
        if let Err(e) = r {
            tracing::error!("truth log write failed, log stopped: {e}");
            self.log = None;
        }
    }

    fn build(&self, kind: StreamKind, est: &crate::physics::QuadState) -> MavMessage {
        let ms = (self.t * 1000.0).round() as u32;
        let us = (self.t * 1e6).round() as u64;
        match kind {
            StreamKind::Heartbeat => self.autopilot.heartbeat(),
            StreamKind::SysStatus => self.sys_status(),
            StreamKind::ExtendedSysState => {
                status::extended_sys_state(self.autopilot.landed_state())
            }
            StreamKind::Attitude => state::attitude(est, ms),
            StreamKind::AttitudeQuaternion => state::attitude_quaternion(est, ms),
            StreamKind::LocalPositionNed => state::local_position_ned(est, ms),
            StreamKind::HighresImu => state::highres_imu(est, self.gravity, us),
            StreamKind::Odometry => {
                state::odometry(est, us, MavEstimatorType::MAV_ESTIMATOR_TYPE_AUTOPILOT)
            }
            StreamKind::Timesync => messages::timesync_request(self.t),
            StreamKind::SystemTime => status::system_time(ms),
            StreamKind::BatteryStatus => messages::battery_status(),
            StreamKind::EstimatorStatus => messages::estimator_status(us, self.est_accuracy_m),
            StreamKind::Altitude => messages::altitude(est, us),
        }
    }

    fn sys_status(&self) -> MavMessage {
        let total = self.stats.sent_downlink + self.stats.dropped_downlink;
        let drop = if total == 0 {
            0
        } else {
            (10_000 * self.stats.dropped_downlink / total).min(10_000) as u16
        };
        status::sys_status(
            messages::BATTERY_MV,
            100,
            drop,
            self.stats.bad_frames.min(u16::MAX as u64) as u16,
            self.ardupilot()
                .then(|| self.autopilot.ahrs_healthy(self.t)),
        )
    }

    fn telemetry(&mut self, out: &mut Outbox) {
        let t = self.t;
        let est = crate::physics::QuadState { t, ..self.est };
        let delay = self.cfg.faults.delay_downlink_s;
        let jitter = self.cfg.faults.jitter_downlink_s;
        // Everything the autopilot announced during the step goes first.
        let announced: Vec<MavMessage> = self.autopilot.out.drain(..).collect();
        for m in announced {
            self.send_down(m, out);
        }
        let lockstep = self.cfg.clock == ClockMode::Lockstep;
        let mut due = std::mem::take(&mut self.due);
        self.streams.due(t, lockstep, &mut due);
        for &kind in &due {
            if !self.available(kind) {
                continue;
            }
            let msg = self.build(kind, &est);
            if kind.is_state() && (delay > 0.0 || jitter > 0.0) {
                // Jitter as a queue makes it: each sample a random extra delay, never
                // overtaking the one before (a late datagram holds back those behind it).
                let extra = if jitter > 0.0 {
                    self.rng_jitter.random::<f64>() * jitter
                } else {
                    0.0
                };
                let after = self.downlink.back().map_or(f64::NEG_INFINITY, |(r, _)| *r);
                self.downlink
                    .push_back(((t + delay + extra).max(after), msg));
            } else {
                self.send_down(msg, out);
            }
        }
        self.due = due;
        while let Some((release, _)) = self.downlink.front() {
            if *release > t + 1e-9 {
                break;
            }
            if let Some((_, m)) = self.downlink.pop_front() {
                self.send_down(m, out);
            }
        }
        if lockstep {
            // The step's clock: never lost or delayed, so a lockstep client can always count.
            out.mavlink
                .push(status::system_time((t * 1000.0).round() as u32));
        }
        self.vicon(out);
    }

    fn send_down(&mut self, m: MavMessage, out: &mut Outbox) {
        if Self::lose(&mut self.rng_down, self.cfg.faults.loss_downlink) {
            self.stats.dropped_downlink += 1;
        } else {
            self.stats.sent_downlink += 1;
            out.mavlink.push(m);
        }
    }

    fn vicon(&mut self, out: &mut Outbox) {
        let v = &self.cfg.vicon;
        if v.rate_hz <= 0.0 || self.t + 1e-9 < self.vicon_next_t {
            return;
        }
        self.vicon_next_t += 1.0 / v.rate_hz;
        if self.vicon_next_t <= self.t {
            self.vicon_next_t = self.t + 1.0 / v.rate_hz;
        }
        let s = self.vehicle.state();
        let obj = ViconObject::from_pose_enu_flu(&v.object, &s.p, &s.q, v.world);
        let mut buf = Vec::with_capacity(80);
        // Frame numbers count camera frames in time (1 at t = 0): a frame the step skipped
        // (lockstep's 20 ms steps under a 100 Hz stream) is a gap in the numbers, so a receiver
        // that times derivatives by frame numbers, as the daemon does, sees the true interval.
        let frame = ((self.t * v.rate_hz).round() as u64 % u32::MAX as u64) as u32 + 1;
        self.vicon_frame = if frame > self.vicon_frame {
            frame
        } else {
            self.vicon_frame.wrapping_add(1)
        };
        if vicon::encode(self.vicon_frame, &[obj], &mut buf).is_ok() {
            out.vicon = Some(buf);
        }
    }

    /// Status messages sent on the wall clock while simulated time stands still (lockstep),
    /// so a client's handshake works before it streams. Uses its own random stream.
    /// ArduPilot sends only HEARTBEAT unasked (and SYS_STATUS once a client asked for it).
    pub fn wall_status(&mut self, out: &mut Outbox) {
        let mut msgs = vec![self.autopilot.heartbeat()];
        if !self.ardupilot() || self.streams.period(StreamKind::SysStatus).is_some() {
            msgs.push(self.sys_status());
        }
        if !self.ardupilot() {
            msgs.push(status::extended_sys_state(self.autopilot.landed_state()));
        }
        for m in msgs {
            if !Self::lose(&mut self.rng_wall, self.cfg.faults.loss_downlink) {
                out.mavlink.push(m);
            }
        }
    }
}
