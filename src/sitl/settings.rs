//! `[sitl]` of `config/quadpilot.toml`: the emulated flight controller's profile, clock,
//! addresses, telemetry rates, the stack parameters it honours (PX4 COM_*, ArduPilot GUID_*),
//! the ground model and the faults it injects. Every key is documented in the .toml.

pub use super::rate_pid::{Px4RatePid, SitlRateLoop};
use crate::config::{join_key, Checker, Validate};
use crate::frames::MocapWorld;
use crate::link::mavlink::modes::AutopilotKind;
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::path::PathBuf;

/// How simulated time advances (see the module docs of [`super`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ClockMode {
    Lockstep,
    Realtime,
}

impl ClockMode {
    pub fn name(self) -> &'static str {
        match self {
            ClockMode::Lockstep => "lockstep",
            ClockMode::Realtime => "realtime",
        }
    }
}

/// What the emulated PX4 does when the offboard stream stops (COM_OBL_RC_ACT).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LossAction {
    Land,
    Hold,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SitlConfig {
    pub profile: AutopilotKind,
    pub clock: ClockMode,
    /// Local UDP address the emulator listens and sends from.
    pub bind: String,
    /// Addresses telemetry is sent to from the start (PX4: 14540 offboard APIs, 14550 GCS).
    pub peers: Vec<String>,
    pub system_id: u8,
    pub component_id: u8,
    pub seed: u64,
    pub start_xy_m: [f64; 2],
    pub start_yaw_deg: f64,
    pub thrust_model_factor: f64,
    pub lockstep_idle_timeout_s: f64,
    /// The emulated vehicle's rate loop: the configured PI or PX4's PID.
    pub rate_loop: SitlRateLoop,
    pub log_path: Option<PathBuf>,
    pub rates: RatesConfig,
    pub px4: Px4Params,
    pub ardupilot: ArduPilotParams,
    pub ground: GroundConfig,
    pub faults: FaultConfig,
    pub vicon: ViconOutputConfig,
    /// MAVLink 2 signing key file, as if set up on the vehicle ("" = no key; a SETUP_SIGNING
    /// message can still set one). Same forms as `[link] signing_key`.
    pub signing_key: String,
    /// Parameters set at start, NAME and number (`quadpilot sitl --param`; not a config key).
    #[serde(skip)]
    pub param_overrides: Vec<(String, f64)>,
}

/// Telemetry rates, Hz of simulated time; 0 turns a stream off (until a client's
/// SET_MESSAGE_INTERVAL). The shipped values are PX4's onboard-link defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RatesConfig {
    pub heartbeat_hz: f64,
    pub sys_status_hz: f64,
    pub extended_sys_state_hz: f64,
    pub attitude_hz: f64,
    pub attitude_quaternion_hz: f64,
    pub local_position_ned_hz: f64,
    pub odometry_hz: f64,
    pub highres_imu_hz: f64,
    pub timesync_hz: f64,
    pub system_time_hz: f64,
    pub battery_status_hz: f64,
    pub estimator_status_hz: f64,
    pub altitude_hz: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Px4Params {
    pub com_of_loss_t_s: f64,
    pub offboard_loss_action: LossAction,
    pub offboard_min_rate_hz: f64,
    pub com_disarm_land_s: f64,
    pub com_disarm_prflt_s: f64,
    pub land_speed_mps: f64,
    /// PX4's rate controller, flown when `[sitl] rate_loop = "px4"`.
    pub rate_pid: Px4RatePid,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArduPilotParams {
    pub guid_options: u32,
    pub guid_timeout_s: f64,
    pub disarm_delay_s: f64,
    pub land_speed_mps: f64,
    pub wpnav_speed_up_mps: f64,
    pub wpnav_speed_dn_mps: f64,
    /// Simulated seconds from boot before arming can pass (ArduCopter refuses with
    /// "Arm: AHRS: EKF3 still initialising" until its EKF has aligned: about 5 s in its SITL).
    pub arming_ready_s: f64,
    /// Simulated seconds from boot before the EKF has a position (no LOCAL_POSITION_NED
    /// before, even when asked: about 40 s in ArduCopter's SITL, until "EKF3 IMU0 is using GPS").
    pub ekf_position_s: f64,
    /// MAV_CMD_SET_MESSAGE_INTERVAL answered (ArduPilot 4.0 on); false answers UNSUPPORTED, as
    /// older firmware does, so only REQUEST_DATA_STREAM's groups stream anything.
    pub message_interval: bool,
}

impl ArduPilotParams {
    /// GUID_OPTIONS bit 3 (value 8): SET_ATTITUDE_TARGET.thrust is thrust, not a climb rate.
    pub fn thrust_is_thrust(&self) -> bool {
        self.guid_options & 8 != 0
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroundConfig {
    pub crash_vertical_speed_mps: f64,
    pub crash_tilt_deg: f64,
    pub land_detect_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultConfig {
    pub loss_uplink: f64,
    pub loss_downlink: f64,
    pub delay_uplink_s: f64,
    pub delay_downlink_s: f64,
    /// A further random delay on state telemetry, uniform in 0 ..= this, s (order kept).
    pub jitter_downlink_s: f64,
    pub sensor_noise: bool,
    pub mass_scale: f64,
    pub thrust_scale: f64,
    pub inertia_scale: f64,
    pub motor_failure: u8,
    pub motor_failure_scale: f64,
    pub motor_failure_at_s: f64,
    pub wind_n: [f64; 3],
    pub gust_n: f64,
    pub gust_interval_s: f64,
    pub gust_duration_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViconOutputConfig {
    /// Where the Object Stream goes; rate 0 turns it off.
    pub target: String,
    pub rate_hz: f64,
    pub object: String,
    pub world: MocapWorld,
}

fn check_addr(c: &mut Checker, prefix: &str, key: &str, s: &str) {
    if s.parse::<SocketAddr>().is_err() {
        c.fail(
            prefix,
            key,
            format!("{s:?} is not an IP:PORT socket address (e.g. \"127.0.0.1:14540\")"),
        );
    }
}

impl Validate for SitlConfig {
    fn validate(&self, c: &mut Checker, prefix: &str) {
        check_addr(c, prefix, "bind", &self.bind);
        for (i, p) in self.peers.iter().enumerate() {
            check_addr(c, prefix, &format!("peers[{i}]"), p);
        }
        c.range_u(prefix, "system_id", self.system_id as u64, 1, 255);
        c.range_u(prefix, "component_id", self.component_id as u64, 1, 255);
        c.range_all(prefix, "start_xy_m", &self.start_xy_m, -1e4, 1e4);
        c.range(prefix, "start_yaw_deg", self.start_yaw_deg, -360.0, 360.0);
        c.range(
            prefix,
            "thrust_model_factor",
            self.thrust_model_factor,
            0.0,
            1.0,
        );
        c.range(
            prefix,
            "lockstep_idle_timeout_s",
            self.lockstep_idle_timeout_s,
            0.02,
            60.0,
        );
        let p = join_key(prefix, "rates");
        let r = &self.rates;
        c.range(&p, "heartbeat_hz", r.heartbeat_hz, 0.2, 50.0);
        for (k, v) in [
            ("sys_status_hz", r.sys_status_hz),
            ("extended_sys_state_hz", r.extended_sys_state_hz),
            ("attitude_hz", r.attitude_hz),
            ("attitude_quaternion_hz", r.attitude_quaternion_hz),
            ("local_position_ned_hz", r.local_position_ned_hz),
            ("odometry_hz", r.odometry_hz),
            ("highres_imu_hz", r.highres_imu_hz),
            ("timesync_hz", r.timesync_hz),
            ("system_time_hz", r.system_time_hz),
            ("battery_status_hz", r.battery_status_hz),
            ("estimator_status_hz", r.estimator_status_hz),
            ("altitude_hz", r.altitude_hz),
        ] {
            c.range(&p, k, v, 0.0, 1000.0);
        }
        let p = join_key(prefix, "px4");
        let x = &self.px4;
        c.range(&p, "com_of_loss_t_s", x.com_of_loss_t_s, 0.05, 60.0);
        c.range(
            &p,
            "offboard_min_rate_hz",
            x.offboard_min_rate_hz,
            0.1,
            100.0,
        );
        c.range(&p, "com_disarm_land_s", x.com_disarm_land_s, 0.0, 60.0);
        c.range(&p, "com_disarm_prflt_s", x.com_disarm_prflt_s, 0.0, 600.0);
        c.range(&p, "land_speed_mps", x.land_speed_mps, 0.1, 5.0);
        x.rate_pid.validate(c, &join_key(&p, "rate_pid"));
        let p = join_key(prefix, "ardupilot");
        let a = &self.ardupilot;
        c.range_u(&p, "guid_options", a.guid_options as u64, 0, 0xFFFF);
        c.range(&p, "guid_timeout_s", a.guid_timeout_s, 0.1, 60.0);
        c.range(&p, "disarm_delay_s", a.disarm_delay_s, 0.0, 127.0);
        c.range(&p, "land_speed_mps", a.land_speed_mps, 0.1, 5.0);
        c.range(&p, "wpnav_speed_up_mps", a.wpnav_speed_up_mps, 0.1, 10.0);
        c.range(&p, "wpnav_speed_dn_mps", a.wpnav_speed_dn_mps, 0.1, 10.0);
        c.range(&p, "arming_ready_s", a.arming_ready_s, 0.0, 3600.0);
        c.range(&p, "ekf_position_s", a.ekf_position_s, 0.0, 3600.0);
        let p = join_key(prefix, "ground");
        let g = &self.ground;
        c.range(
            &p,
            "crash_vertical_speed_mps",
            g.crash_vertical_speed_mps,
            0.1,
            50.0,
        );
        c.range(&p, "crash_tilt_deg", g.crash_tilt_deg, 1.0, 180.0);
        c.range(&p, "land_detect_s", g.land_detect_s, 0.0, 10.0);
        let p = join_key(prefix, "faults");
        let f = &self.faults;
        c.range(&p, "loss_uplink", f.loss_uplink, 0.0, 1.0);
        c.range(&p, "loss_downlink", f.loss_downlink, 0.0, 1.0);
        c.range(&p, "delay_uplink_s", f.delay_uplink_s, 0.0, 2.0);
        c.range(&p, "delay_downlink_s", f.delay_downlink_s, 0.0, 2.0);
        c.range(&p, "jitter_downlink_s", f.jitter_downlink_s, 0.0, 2.0);
        c.range(&p, "mass_scale", f.mass_scale, 0.2, 5.0);
        c.range(&p, "thrust_scale", f.thrust_scale, 0.2, 5.0);
        c.range(&p, "inertia_scale", f.inertia_scale, 0.2, 5.0);
        c.range_u(&p, "motor_failure", f.motor_failure as u64, 0, 4);
        c.range(&p, "motor_failure_scale", f.motor_failure_scale, 0.0, 1.0);
        c.range(&p, "motor_failure_at_s", f.motor_failure_at_s, 0.0, 1e6);
        c.range_all(&p, "wind_n", &f.wind_n, -50.0, 50.0);
        c.range(&p, "gust_n", f.gust_n, 0.0, 50.0);
        c.range(&p, "gust_interval_s", f.gust_interval_s, 0.1, 1e4);
        c.range(&p, "gust_duration_s", f.gust_duration_s, 0.01, 60.0);
        let p = join_key(prefix, "vicon");
        check_addr(c, &p, "target", &self.vicon.target);
        c.range(&p, "rate_hz", self.vicon.rate_hz, 0.0, 1000.0);
        crate::link::validate_object_name(&self.vicon.object, c, &p, "object");
    }
}

impl SitlConfig {
    /// Apply `--fault key=value` overrides to `[sitl.faults]`; the value is a TOML literal
    /// (`0.1`, `true`, `[0.0, 1.0, 0.0]`). Unknown keys are refused with the allowed list.
    pub fn apply_fault_override(&mut self, spec: &str) -> Result<(), String> {
        let (key, value) = spec
            .split_once('=')
            .ok_or_else(|| format!("--fault {spec:?}: expected KEY=VALUE"))?;
        let key = key.trim();
        let mut table = toml::Value::try_from(&self.faults)
            .map_err(|e| format!("--fault: cannot represent faults: {e}"))?;
        let allowed: Vec<String> = table
            .as_table()
            .map(|t| t.keys().cloned().collect())
            .unwrap_or_default();
        if !allowed.iter().any(|k| k == key) {
            return Err(format!(
                "--fault {spec:?}: unknown key {key:?}; allowed: {}",
                allowed.join(", ")
            ));
        }
        let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("v = {}", value.trim()))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .ok_or_else(|| format!("--fault {spec:?}: {value:?} is not a TOML value"))?;
        // Integers are fine where floats are expected.
        let parsed = match (&table[key], parsed) {
            (toml::Value::Float(_), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
            (_, v) => v,
        };
        table
            .as_table_mut()
            .expect("faults is a table")
            .insert(key.to_string(), parsed);
        self.faults = table
            .try_into()
            .map_err(|e| format!("--fault {spec:?}: {e}"))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> SitlConfig {
        crate::program::ProgramFile::load_default()
            .expect("config/quadpilot.toml")
            .sitl
    }

    #[test]
    fn fault_overrides() {
        let mut c = cfg();
        c.apply_fault_override("loss_uplink=0.25").unwrap();
        assert_eq!(c.faults.loss_uplink, 0.25);
        c.apply_fault_override("motor_failure = 2").unwrap();
        assert_eq!(c.faults.motor_failure, 2);
        c.apply_fault_override("mass_scale=1").unwrap();
        assert_eq!(c.faults.mass_scale, 1.0);
        c.apply_fault_override("wind_n=[1.0, 0.0, 0.0]").unwrap();
        assert_eq!(c.faults.wind_n, [1.0, 0.0, 0.0]);
        let e = c.apply_fault_override("bogus=1").unwrap_err();
        assert!(e.contains("allowed:") && e.contains("loss_uplink"), "{e}");
        assert!(c.apply_fault_override("sensor_noise=maybe").is_err());
        assert!(c.apply_fault_override("loss_uplink").is_err());
    }
}

#[cfg(test)]
mod program_file_tests {
    use crate::config::parse;
    use crate::program::ProgramFile;
    use std::path::Path;

    fn text() -> String {
        std::fs::read_to_string(crate::config::default_config_dir().join("quadpilot.toml")).unwrap()
    }

    fn err(from: &str, to: &str) -> crate::config::ConfigError {
        let t = text();
        assert!(t.contains(from), "{from}");
        parse::<ProgramFile>(Path::new("quadpilot.toml"), &t.replacen(from, to, 1)).unwrap_err()
    }

    #[test]
    fn the_shipped_file_loads() {
        let p = ProgramFile::load_default().unwrap();
        assert_eq!(
            p.link.endpoint().unwrap().to_string(),
            "udpin:0.0.0.0:14540"
        );
        assert_eq!(p.sitl.px4.com_of_loss_t_s, 1.0);
    }

    #[test]
    fn errors_name_the_key_and_what_is_allowed() {
        let e = err(
            "connection = \"udpin:0.0.0.0:14540\"",
            "connection = \"udp:14540\"",
        );
        assert_eq!(e.key, "link.connection");
        assert!(e.message.contains("allowed forms"), "{e}");
        let e = err("com_of_loss_t_s = 1.0", "com_of_loss_t_s = -1.0");
        assert_eq!(e.key, "sitl.px4.com_of_loss_t_s");
        let e = err(
            "loss_uplink = 0.0",
            "loss_uplink = 0.0\nloss_sideways = 1.0",
        );
        assert_eq!(e.key, "sitl.faults.loss_sideways");
        let e = err(
            "offboard_loss_action = \"land\"",
            "offboard_loss_action = \"panic\"",
        );
        assert!(
            e.message.contains("land") && e.message.contains("hold"),
            "{e}"
        );
        let e = err("bind = \"127.0.0.1:14580\"", "bind = \"localhost\"");
        assert_eq!(e.key, "sitl.bind");
        let e = err(
            "object = \"quadpilot\"",
            "object = \"a-name-that-is-far-too-long-for-vicon\"",
        );
        assert_eq!(e.key, "link.vicon.object");
    }
}
