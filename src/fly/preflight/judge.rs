//! The preflight's verdicts: which autopilot parameters to read for a configuration, and what
//! each value read means for the flight. Pure: names and numbers in, findings out.
//!
//! Values are numbers whatever their MAVLink type (PX4's bytewise INT32 and ArduPilot's C-cast
//! integers decoded by the caller); `None` is a parameter the autopilot did not answer for
//! (PX4 SITL has no MAV_n_CONFIG, older ArduPilot no MAV_GCS_SYSID): reported, never fatal.

use crate::fly::config::MocapForward;
use crate::link::mavlink::modes::AutopilotKind;
use serde::Serialize;
use std::collections::BTreeMap;

/// How much a finding matters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Severity {
    /// Checked, as it should be.
    Ok,
    /// Worth knowing or changing; the flight is neither stopped nor made unsafe by it.
    Advisory,
    /// The flight would happen, but a failure would not end safely.
    Unsafe,
    /// The flight would not happen (refused, or the vehicle would not fly as commanded).
    Blocks,
}

impl Severity {
    pub fn label(self) -> &'static str {
        match self {
            Severity::Ok => "ok",
            Severity::Advisory => "advisory",
            Severity::Unsafe => "UNSAFE",
            Severity::Blocks => "BLOCKS",
        }
    }
}

/// One verdict: a parameter (or a stream), what was read, what to set and why.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Finding {
    pub severity: Severity,
    /// The parameter (or stream) judged.
    pub param: String,
    /// The value read, as text; "absent" when the autopilot has no such parameter.
    pub read: String,
    /// The value to set ("" when nothing is to change).
    pub set: String,
    pub why: String,
}

/// What the verdicts depend on besides the values.
#[derive(Debug, Clone)]
pub struct Context {
    pub kind: AutopilotKind,
    /// `[fly] state_source = "vicon"`.
    pub vicon: bool,
    pub forward: MocapForward,
    /// The daemon's link is a serial port (not UDP or TCP through a router or a SITL).
    pub serial: bool,
    /// The control period, s (the offboard-loss timeout must cover a few).
    pub control_period_s: f64,
    /// The daemon's own streams, bytes/s on the wire (state and IMU at the rates asked).
    pub stream_bytes_per_s: f64,
    /// `[link.thrust_curve] hover_throttle`.
    pub hover_throttle: f64,
    /// SYS_STATUS's RC receiver: healthy (a transmitter is on and bound), or not; `None`
    /// without a SYS_STATUS.
    pub rc_signal: Option<bool>,
}

/// Bytes on the wire of the state streams at `state_hz` / `imu_hz` (MAVLink 2: 12 header +
/// payload + 2 CRC): ODOMETRY (232) on PX4, LOCAL_POSITION_NED (28) + ATTITUDE_QUATERNION (48)
/// on ArduPilot, HIGHRES_IMU (63).
pub fn stream_bytes_per_s(kind: AutopilotKind, state_hz: f64, imu_hz: f64) -> f64 {
    let state = match kind {
        AutopilotKind::Px4 => 246.0,
        AutopilotKind::Ardupilot => 42.0 + 62.0,
    };
    state * state_hz + 77.0 * imu_hz
}

/// Parameter values read: `None` = the autopilot does not have it.
pub type Values = BTreeMap<String, Option<f64>>;

/// PX4's MAV_n_CONFIG serial ports and their baud parameters.
fn px4_port_baud(config: i64) -> Option<String> {
    match config {
        101..=104 => Some(format!("SER_TEL{}_BAUD", config - 100)),
        _ => None,
    }
}

fn px4_port_name(config: i64) -> String {
    match config {
        0 => "disabled".into(),
        101..=104 => format!("TELEM {}", config - 100),
        201..=203 => format!("GPS {}", config - 200),
        300 => "Radio Controller".into(),
        1000 => "Ethernet".into(),
        n => format!("port {n}"),
    }
}

/// PX4 MAVLink instances checked.
const PX4_INSTANCES: [u8; 3] = [0, 1, 2];
/// ArduPilot serial ports checked (SERIAL0 is USB).
const AP_PORTS: std::ops::RangeInclusive<u8> = 1..=7;
const PX4_ONBOARD: i64 = 2;

/// The names to read, given what was read so far (some depend on others: the baud of the
/// port that carries the onboard link). Read until this returns nothing unread.
pub fn wanted(ctx: &Context, v: &Values) -> Vec<String> {
    let mut w: Vec<String> = Vec::new();
    let get = |n: &str| v.get(n).copied().flatten();
    match ctx.kind {
        AutopilotKind::Px4 => {
            for n in [
                "COM_OF_LOSS_T",
                "COM_OBL_RC_ACT",
                "COM_RC_IN_MODE",
                "MPC_THR_HOVER",
            ] {
                w.push(n.into());
            }
            for i in PX4_INSTANCES {
                for p in ["CONFIG", "MODE", "RATE"] {
                    w.push(format!("MAV_{i}_{p}"));
                }
                if let (Some(c), Some(m)) = (
                    get(&format!("MAV_{i}_CONFIG")),
                    get(&format!("MAV_{i}_MODE")),
                ) {
                    if m as i64 == PX4_ONBOARD {
                        w.extend(px4_port_baud(c as i64));
                    }
                }
            }
            if ctx.vicon && ctx.forward != MocapForward::None {
                w.push("EKF2_EV_CTRL".into());
                w.push("EKF2_HGT_REF".into());
            }
        }
        AutopilotKind::Ardupilot => {
            for n in [
                "GUID_OPTIONS",
                "FS_GCS_ENABLE",
                "MOT_THST_HOVER",
                "ATC_ANGLE_BOOST",
            ] {
                w.push(n.into());
            }
            for n in AP_PORTS {
                let proto = format!("SERIAL{n}_PROTOCOL");
                if matches!(get(&proto), Some(p) if p == 1.0 || p == 2.0) {
                    w.push(format!("SERIAL{n}_BAUD"));
                }
                w.push(proto);
            }
            if ctx.vicon && ctx.forward != MocapForward::None {
                for n in [
                    "VISO_TYPE",
                    "EK3_SRC1_POSXY",
                    "EK3_SRC1_VELXY",
                    "EK3_SRC1_POSZ",
                    "EK3_SRC1_YAW",
                ] {
                    w.push(n.into());
                }
            }
        }
    }
    w
}

/// A number as PX4 and ArduPilot print it (integers without a fraction).
pub fn show(x: f64) -> String {
    if x.fract() == 0.0 && x.abs() < 1e15 {
        format!("{}", x as i64)
    } else {
        // Parameter values are f32 on the wire: printed as the shortest f32 that reads back.
        format!("{}", x as f32)
    }
}

struct Out<'a> {
    v: &'a Values,
    f: Vec<Finding>,
}

impl Out<'_> {
    fn read(&self, name: &str) -> Option<f64> {
        self.v.get(name).copied().flatten()
    }

    fn shown(&self, name: &str) -> String {
        match self.v.get(name) {
            Some(Some(x)) => show(*x),
            Some(None) => "absent".into(),
            None => "not read".into(),
        }
    }

    fn push(&mut self, severity: Severity, param: &str, set: &str, why: impl Into<String>) {
        let read = self.shown(param);
        self.f.push(Finding {
            severity,
            param: param.into(),
            read,
            set: set.into(),
            why: why.into(),
        });
    }

    /// `name` is absent: said, as an advisory (nothing to judge).
    fn absent(&mut self, name: &str, what: &str) -> bool {
        if self.read(name).is_some() {
            return false;
        }
        self.push(
            Severity::Advisory,
            name,
            "",
            format!("not answered by the autopilot ({what}): not checked"),
        );
        true
    }
}

/// Every verdict on `v` for `ctx`, in the order read.
pub fn judge(ctx: &Context, v: &Values) -> Vec<Finding> {
    let mut o = Out { v, f: Vec::new() };
    match ctx.kind {
        AutopilotKind::Px4 => px4(ctx, &mut o),
        AutopilotKind::Ardupilot => ardupilot(ctx, &mut o),
    }
    o.f
}

fn hover(o: &mut Out, name: &str, ctx: &Context) {
    let Some(h) = o.read(name) else {
        o.absent(name, "the autopilot's hover throttle");
        return;
    };
    let want = show_f(ctx.hover_throttle);
    let ratio = ctx.hover_throttle / h.max(1e-6);
    if !(0.8..=1.25).contains(&ratio) {
        o.push(
            Severity::Advisory,
            name,
            &want,
            format!(
                "the autopilot's hover throttle is {} and [link.thrust_curve] hover_throttle is \
                 {want}: one of them is wrong (the daemon re-estimates in flight, within \
                 0.6-1.6x of its own); set both to the vehicle's",
                show_f(h)
            ),
        );
    } else {
        o.push(
            Severity::Ok,
            name,
            "",
            format!("within 25 % of [link.thrust_curve] hover_throttle {want}"),
        );
    }
}

fn show_f(x: f64) -> String {
    let s = format!("{x:.3}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// PX4's verdicts, in the order [`wanted`] names the parameters.
fn px4(ctx: &Context, o: &mut Out) {
    px4_offboard_loss_timeout(ctx, o);
    px4_offboard_loss_action(o);
    px4_manual_control(ctx, o);
    hover(o, "MPC_THR_HOVER", ctx);
    px4_instances(ctx, o);
    if ctx.vicon && ctx.forward != MocapForward::None {
        px4_external_vision(o);
    }
}

/// COM_OF_LOSS_T against the control period.
fn px4_offboard_loss_timeout(ctx: &Context, o: &mut Out) {
    use Severity::*;
    // COM_OF_LOSS_T: how long PX4 flies the last setpoint (body rates and thrust) after the
    // daemon stops.
    if !o.absent("COM_OF_LOSS_T", "offboard loss timeout") {
        let t = o.read("COM_OF_LOSS_T").unwrap_or(0.0);
        let floor = 3.0 * ctx.control_period_s;
        if t < floor {
            o.push(
                Blocks,
                "COM_OF_LOSS_T",
                "0.5",
                format!(
                    "under three control periods ({:.2} s): PX4 would see the offboard stream \
                     lost between setpoints",
                    floor
                ),
            );
        } else if t > 1.0 {
            o.push(
                Unsafe,
                "COM_OF_LOSS_T",
                "0.5",
                format!(
                    "PX4 keeps flying the last body rates and thrust for {} s after the daemon \
                     stops before its failsafe acts; 0.5-1.0 s",
                    show(t)
                ),
            );
        } else if t < 0.3 {
            o.push(
                Advisory,
                "COM_OF_LOSS_T",
                "0.5",
                "a few lost setpoints (a radio, a loaded companion computer) end the flight",
            );
        } else {
            o.push(Ok, "COM_OF_LOSS_T", "", "offboard loss acts within 1 s");
        }
    }
}

/// COM_OBL_RC_ACT: what PX4 does when the offboard stream is lost.
fn px4_offboard_loss_action(o: &mut Out) {
    use Severity::*;
    if !o.absent("COM_OBL_RC_ACT", "offboard loss action") {
        let a = o.read("COM_OBL_RC_ACT").unwrap_or(-1.0) as i64;
        let (sev, why) = match a {
            4 => (Ok, "Land".to_string()),
            5 => (Ok, "Hold".to_string()),
            0 => (
                Advisory,
                "Position mode: held on a pilot's centred sticks (without a position estimate \
                 PX4 falls back to Altitude or Land); Land (4) is the predictable choice under \
                 motion capture"
                    .to_string(),
            ),
            1 => (
                Unsafe,
                "Altitude mode: drifts horizontally with nobody on the sticks".into(),
            ),
            2 => (
                Unsafe,
                "Stabilized: attitude only, the throttle is the pilot's".into(),
            ),
            3 => (
                Unsafe,
                "Return: climbs to RTL_RETURN_ALT (30 m by default) first, through any ceiling"
                    .into(),
            ),
            6 => (Unsafe, "Terminate: the motors stop in the air".into()),
            7 => (Unsafe, "Disarm: the motors stop in the air".into()),
            n => (Unsafe, format!("{n} is not one of PX4's actions (0-7)")),
        };
        let set = if sev == Ok { "" } else { "4" };
        o.push(sev, "COM_OBL_RC_ACT", set, format!("offboard loss: {why}"));
    }
}

/// COM_RC_IN_MODE: whether a safety pilot's transmitter can take over.
fn px4_manual_control(ctx: &Context, o: &mut Out) {
    use Severity::*;
    if !o.absent("COM_RC_IN_MODE", "manual control input") {
        let m = o.read("COM_RC_IN_MODE").unwrap_or(-1.0) as i64;
        match m {
            0 | 2 | 3 | 5..=8 if ctx.rc_signal == Some(false) => o.push(
                Advisory,
                "COM_RC_IN_MODE",
                "",
                "RC is used, but SYS_STATUS shows no RC receiver signal now: switch the safety \
                 pilot's transmitter on before flying (PX4 SIH armed and flew OFFBOARD without \
                 one)",
            ),
            0 | 2 | 3 | 5..=8 => o.push(
                Ok,
                "COM_RC_IN_MODE",
                "",
                "RC is used: a safety pilot's transmitter can take over and kill",
            ),
            1 => o.push(
                Unsafe,
                "COM_RC_IN_MODE",
                "0",
                "MAVLink joystick only: no RC transmitter, so no safety pilot's kill or mode \
                 switch",
            ),
            4 => o.push(
                Unsafe,
                "COM_RC_IN_MODE",
                "0",
                "manual control disabled: no safety pilot's transmitter, kill or mode switch \
                 (for SITL only)",
            ),
            n => o.push(
                Unsafe,
                "COM_RC_IN_MODE",
                "0",
                format!("{n} is not one of PX4's modes (0-8)"),
            ),
        }
    }
}

/// EKF2 fusing the forwarded motion capture (EKF2_EV_CTRL, EKF2_HGT_REF).
fn px4_external_vision(o: &mut Out) {
    use Severity::*;
    if !o.absent("EKF2_EV_CTRL", "EKF2 external vision") {
        let bits = o.read("EKF2_EV_CTRL").unwrap_or(0.0) as i64;
        // bit 0 horizontal position, 1 vertical position, 2 velocity, 3 yaw.
        let missing: Vec<&str> = [
            (1, "horizontal position"),
            (2, "vertical position"),
            (8, "yaw"),
        ]
        .iter()
        .filter(|(b, _)| bits & b == 0)
        .map(|(_, n)| *n)
        .collect();
        if missing.is_empty() {
            o.push(
                Ok,
                "EKF2_EV_CTRL",
                "",
                "EKF2 fuses the forwarded motion capture",
            );
        } else {
            o.push(
                Unsafe,
                "EKF2_EV_CTRL",
                "15",
                format!(
                    "EKF2 does not fuse the forwarded motion capture's {}: PX4's own \
                         estimate (its failsafes and landing) has no position indoors",
                    missing.join(", ")
                ),
            );
        }
    }
    if !o.absent("EKF2_HGT_REF", "EKF2 height reference") {
        if o.read("EKF2_HGT_REF") == Some(3.0) {
            o.push(Ok, "EKF2_HGT_REF", "", "height from vision");
        } else {
            o.push(
                Advisory,
                "EKF2_HGT_REF",
                "3",
                "height is not referenced to vision: PX4's altitude drifts from the \
                     motion capture's (barometer indoors)",
            );
        }
    }
}

/// The MAVLink instance in Onboard mode, and whether its byte rate carries the daemon's
/// streams.
fn px4_instances(ctx: &Context, o: &mut Out) {
    use Severity::*;
    let configured: Vec<u8> = PX4_INSTANCES
        .iter()
        .copied()
        .filter(|i| o.read(&format!("MAV_{i}_CONFIG")).is_some())
        .collect();
    if configured.is_empty() {
        let why = "no MAV_n_CONFIG: this PX4 starts its MAVLink instances otherwise (SITL \
                   starts its onboard UDP link itself); the stream rates below are the check";
        let sev = if ctx.serial { Unsafe } else { Advisory };
        o.push(
            sev,
            "MAV_1_CONFIG",
            if ctx.serial { "102" } else { "" },
            why,
        );
        return;
    }
    let Some((i, c)) = px4_onboard_instance(ctx, o, &configured) else {
        return;
    };
    px4_instance_rate(ctx, o, i, c);
}

/// The first enabled instance in Onboard mode among `configured`, (instance, MAV_n_CONFIG);
/// `None`, said as a finding, when there is none.
fn px4_onboard_instance(ctx: &Context, o: &mut Out, configured: &[u8]) -> Option<(u8, i64)> {
    use Severity::*;
    let mut onboard = None;
    for i in configured {
        let c = o.read(&format!("MAV_{i}_CONFIG")).unwrap_or(0.0) as i64;
        let m = o.read(&format!("MAV_{i}_MODE"));
        if c != 0 && m == Some(PX4_ONBOARD as f64) {
            onboard = Some((*i, c));
            break;
        }
    }
    let Some(found) = onboard else {
        let list: Vec<String> = configured
            .iter()
            .map(|i| {
                format!(
                    "MAV_{i}_CONFIG {} ({}), MAV_{i}_MODE {}",
                    o.shown(&format!("MAV_{i}_CONFIG")),
                    px4_port_name(o.read(&format!("MAV_{i}_CONFIG")).unwrap_or(0.0) as i64),
                    o.shown(&format!("MAV_{i}_MODE"))
                )
            })
            .collect();
        let sev = if ctx.serial { Unsafe } else { Advisory };
        o.push(
            sev,
            "MAV_1_MODE",
            "2",
            format!(
                "no enabled MAVLink instance is in Onboard mode ({}): set MAV_1_CONFIG 102 \
                 (TELEM 2, the companion computer's port), MAV_1_MODE 2, MAV_1_RATE 0{}",
                list.join("; "),
                if ctx.serial {
                    ""
                } else {
                    " (over UDP the daemon may be on an instance started otherwise)"
                }
            ),
        );
        return None;
    };
    Some(found)
}

/// The Onboard instance `i` on port `c`: MAV_n_RATE (or half the port's baud) against the
/// daemon's streams.
fn px4_instance_rate(ctx: &Context, o: &mut Out, i: u8, c: i64) {
    use Severity::*;
    let need = (ctx.stream_bytes_per_s * 1.25).ceil();
    let mode = format!("MAV_{i}_MODE");
    o.push(
        Ok,
        &mode,
        "",
        format!("instance {i} on {} is in Onboard mode", px4_port_name(c)),
    );
    let rate_name = format!("MAV_{i}_RATE");
    if o.absent(&rate_name, "the instance's byte rate") {
        return;
    }
    let rate = o.read(&rate_name).unwrap_or(0.0);
    let baud_name = px4_port_baud(c);
    let baud = baud_name.as_deref().and_then(|b| o.read(b));
    let (cap, how) = if rate > 0.0 {
        let cap = baud.map_or(rate, |b| rate.min(b / 10.0));
        (Some(cap), format!("{} B/s", show(rate)))
    } else {
        (
            baud.map(|b| b / 20.0),
            match (&baud_name, baud) {
                (Some(n), Some(b)) => format!("0 = half of {n} {} / 10", show(b)),
                _ => "0 = half the port's baud rate".into(),
            },
        )
    };
    match cap {
        Some(cap) if cap < need => {
            o.push(
                Blocks,
                &rate_name,
                "0",
                format!(
                "the instance may send {} B/s ({how}); the daemon's state streams need about {} \
                 B/s: PX4 lowers every stream's rate to fit, and the daemon refuses to arm{}",
                show(cap.round()),
                show(need),
                if rate == 0.0 { "; raise the port's baud rate (921600)" } else { "" }
            ),
            )
        }
        Some(cap) => o.push(
            Ok,
            &rate_name,
            "",
            format!(
                "{} B/s for the {} B/s needed ({how})",
                show(cap.round()),
                show(need)
            ),
        ),
        None => o.push(
            Advisory,
            &rate_name,
            "",
            format!(
                "{how}; the port's baud rate was not read: the stream rates below are the check"
            ),
        ),
    }
}

/// ArduCopter's verdicts, in the order [`wanted`] names the parameters.
fn ardupilot(ctx: &Context, o: &mut Out) {
    ardupilot_guided_options(o);
    ardupilot_gcs_failsafe(ctx, o);
    hover(o, "MOT_THST_HOVER", ctx);
    ardupilot_angle_boost(o);
    ardupilot_ports(ctx, o);
    if ctx.vicon && ctx.forward != MocapForward::None {
        ardupilot_external_vision(o);
    }
}

/// GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET's thrust read as thrust.
fn ardupilot_guided_options(o: &mut Out) {
    use Severity::*;
    if !o.absent("GUID_OPTIONS", "guided mode options") {
        let g = o.read("GUID_OPTIONS").unwrap_or(0.0) as i64;
        if g & 8 != 0 {
            o.push(
                Ok,
                "GUID_OPTIONS",
                "",
                "bit 3: SET_ATTITUDE_TARGET's thrust is thrust",
            );
        } else {
            o.push(
                Blocks,
                "GUID_OPTIONS",
                &show((g | 8) as f64),
                "bit 3 (8) unset: ArduCopter reads SET_ATTITUDE_TARGET's thrust as a climb rate \
                 (0.5 holds), so the daemon's thrust curve means nothing and the vehicle does not \
                 climb at hover thrust",
            );
        }
    }
}

/// FS_GCS_ENABLE: what a lost ground station does.
fn ardupilot_gcs_failsafe(ctx: &Context, o: &mut Out) {
    use Severity::*;
    if !o.absent("FS_GCS_ENABLE", "ground station failsafe") {
        let f = o.read("FS_GCS_ENABLE").unwrap_or(0.0) as i64;
        // Acts only once a ground station (MAV_GCS_SYSID, 255) was heard and then lost for
        // FS_GCS_TIMEOUT; the daemon's heartbeat does not count.
        match f {
            0 => o.push(
                Ok,
                "FS_GCS_ENABLE",
                "",
                "no ground-station failsafe; the daemon's own failsafes and GUID_TIMEOUT act",
            ),
            5 | 7 => o.push(
                Ok,
                "FS_GCS_ENABLE",
                "",
                "a ground station lost (once heard) lands: the daemon hands over",
            ),
            1 | 2 | 3 | 4 | 6 if ctx.vicon => o.push(
                Unsafe,
                "FS_GCS_ENABLE",
                "5",
                "a ground station lost (once heard, for FS_GCS_TIMEOUT) starts RTL / SmartRTL, \
                 which climbs to RTL_ALT (15 m by default) over a motion-capture room; Land (5)",
            ),
            1 | 2 | 3 | 4 | 6 => o.push(
                Advisory,
                "FS_GCS_ENABLE",
                "5",
                "a ground station lost (once heard, for FS_GCS_TIMEOUT) ends the flight in RTL \
                 (climbs to RTL_ALT first); the daemon hands over. Land (5) or 0 to leave it to \
                 the daemon",
            ),
            n => o.push(
                Unsafe,
                "FS_GCS_ENABLE",
                "0",
                format!("{n} is not one of ArduCopter's actions (0-7)"),
            ),
        }
    }
}

/// ATC_ANGLE_BOOST: thrust raised with tilt.
fn ardupilot_angle_boost(o: &mut Out) {
    use Severity::*;
    if !o.absent("ATC_ANGLE_BOOST", "thrust boost with tilt") {
        if o.read("ATC_ANGLE_BOOST") == Some(0.0) {
            o.push(
                Ok,
                "ATC_ANGLE_BOOST",
                "",
                "thrust is the collective the daemon sends",
            );
        } else {
            o.push(
                Advisory,
                "ATC_ANGLE_BOOST",
                "0",
                "on, ArduCopter divides the commanded thrust by cos(tilt) (fading past about 84 \
                 deg): the policy's banked racing turns get more thrust than commanded",
            );
        }
    }
}

/// VISO_TYPE and the EKF3 sources taking the forwarded motion capture.
fn ardupilot_external_vision(o: &mut Out) {
    use Severity::*;
    if !o.absent("VISO_TYPE", "visual odometry") {
        if o.read("VISO_TYPE") == Some(1.0) {
            o.push(Ok, "VISO_TYPE", "", "MAVLink: the forwarded pose is taken");
        } else {
            o.push(
                Unsafe,
                "VISO_TYPE",
                "1",
                "ArduPilot ignores the forwarded motion capture without VISO_TYPE 1 \
                     (MAVLink): its own estimate (LAND, LOITER) has no position indoors",
            );
        }
    }
    for (name, sev) in [
        ("EK3_SRC1_POSXY", Unsafe),
        ("EK3_SRC1_YAW", Unsafe),
        ("EK3_SRC1_POSZ", Advisory),
    ] {
        if o.absent(name, "EKF3 source") {
            continue;
        }
        if o.read(name) == Some(6.0) {
            o.push(Ok, name, "", "ExternalNav (the motion capture)");
        } else {
            o.push(
                sev,
                name,
                "6",
                "EKF3 does not take this from the forwarded motion capture (6 = ExternalNav)",
            );
        }
    }
    if !o.absent("EK3_SRC1_VELXY", "EKF3 source") {
        match o.read("EK3_SRC1_VELXY").map(|x| x as i64) {
            Some(0 | 6) => o.push(Ok, "EK3_SRC1_VELXY", "", "ExternalNav or none"),
            _ => o.push(
                Advisory,
                "EK3_SRC1_VELXY",
                "6",
                "horizontal velocity from a source indoors lacks (GPS); 6 (ExternalNav) or 0",
            ),
        }
    }
}

fn ardupilot_ports(ctx: &Context, o: &mut Out) {
    use Severity::*;
    let need_baud = ctx.stream_bytes_per_s * 1.25 * 10.0;
    let mavlink: Vec<(u8, i64)> = AP_PORTS
        .filter_map(|n| {
            let p = o.read(&format!("SERIAL{n}_PROTOCOL"))? as i64;
            (p == 1 || p == 2).then_some((n, p))
        })
        .collect();
    if mavlink.is_empty() {
        let sev = if ctx.serial { Blocks } else { Advisory };
        o.push(
            sev,
            "SERIAL2_PROTOCOL",
            "2",
            "no serial port (SERIAL1-7) speaks MAVLink: set the companion computer's port \
             (TELEM2 = SERIAL2 on most boards) to 2 (MAVLink 2)",
        );
        return;
    }
    for (n, p) in mavlink {
        let proto = format!("SERIAL{n}_PROTOCOL");
        if p == 1 {
            o.push(
                Advisory,
                &proto,
                "2",
                "MAVLink 1 on this port: no signing, no message ids above 255; if this is the \
                 companion computer's port, set 2 (MAVLink 2)",
            );
        } else {
            o.push(Ok, &proto, "", "MAVLink 2");
        }
        let baud_name = format!("SERIAL{n}_BAUD");
        let Some(b) = o.read(&baud_name) else {
            o.absent(&baud_name, "the port's baud rate");
            continue;
        };
        let baud = ardupilot_baud(b as i64) as f64;
        if baud >= need_baud {
            o.push(Ok, &baud_name, "", format!("{} baud", show(baud)));
        } else if ctx.serial {
            o.push(
                Advisory,
                &baud_name,
                "921",
                format!(
                    "{} baud carries about {} B/s; the daemon's state streams need about {} B/s \
                     if this is the companion computer's port (the stream rates below are the \
                     check)",
                    show(baud),
                    show((baud / 10.0).round()),
                    show((need_baud / 10.0).ceil()),
                ),
            );
        } else {
            o.push(
                Ok,
                &baud_name,
                "",
                format!(
                    "{} baud (too slow for the daemon's streams on a serial link; this link is \
                     not serial)",
                    show(baud)
                ),
            );
        }
    }
}

/// ArduPilot's SERIALn_BAUD in bits/s (AP_SerialManager's mapping: 57 = 57600, 921 = 921600,
/// 111 = 111100, over 2000 the rate itself, otherwise thousands; 0 or less is 57600).
pub fn ardupilot_baud(code: i64) -> i64 {
    match code {
        i64::MIN..=0 => 57_600,
        1 => 1200,
        2 => 2400,
        4 => 4800,
        9 => 9600,
        19 => 19_200,
        38 => 38_400,
        57 => 57_600,
        111 => 111_100,
        115 => 115_200,
        230 => 230_400,
        460 => 460_800,
        921 => 921_600,
        2001.. => code,
        n => n * 1000,
    }
}

/// The worst severity of `f` (`Ok` when empty).
pub fn worst(f: &[Finding]) -> Severity {
    f.iter().map(|f| f.severity).max().unwrap_or(Severity::Ok)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctx(kind: AutopilotKind) -> Context {
        Context {
            kind,
            vicon: false,
            forward: MocapForward::VisionPositionEstimate,
            serial: false,
            control_period_s: 0.02,
            stream_bytes_per_s: stream_bytes_per_s(kind, 50.0, 50.0),
            hover_throttle: 0.173,
            rc_signal: None,
        }
    }

    fn values(pairs: &[(&str, Option<f64>)]) -> Values {
        pairs.iter().map(|(n, v)| (n.to_string(), *v)).collect()
    }

    fn find<'a>(f: &'a [Finding], name: &str) -> &'a Finding {
        f.iter()
            .find(|f| f.param == name)
            .unwrap_or_else(|| panic!("no finding for {name}: {f:#?}"))
    }

    /// PX4 SIH's answers (main 2026-08, the tools' parameters but COM_RC_IN_MODE).
    fn px4_sih() -> Values {
        values(&[
            ("COM_OF_LOSS_T", Some(1.0)),
            ("COM_OBL_RC_ACT", Some(4.0)),
            ("COM_RC_IN_MODE", Some(3.0)),
            ("MPC_THR_HOVER", Some(0.173)),
            ("MAV_0_CONFIG", None),
            ("MAV_0_MODE", Some(0.0)),
            ("MAV_0_RATE", Some(1200.0)),
            ("MAV_1_CONFIG", None),
            ("MAV_1_MODE", Some(2.0)),
            ("MAV_1_RATE", Some(0.0)),
            ("MAV_2_CONFIG", None),
            ("MAV_2_MODE", Some(0.0)),
            ("MAV_2_RATE", Some(0.0)),
        ])
    }

    #[test]
    fn px4_defaults_pass_and_the_sitl_instances_are_said() {
        let c = ctx(AutopilotKind::Px4);
        let v = px4_sih();
        assert!(wanted(&c, &v).iter().all(|n| v.contains_key(n)));
        let f = judge(&c, &v);
        assert_eq!(worst(&f), Severity::Advisory, "{f:#?}");
        assert_eq!(find(&f, "MAV_1_CONFIG").severity, Severity::Advisory);
        assert_eq!(find(&f, "COM_OF_LOSS_T").severity, Severity::Ok);
        // Over a serial link the same answers mean nothing configured the port.
        let f = judge(&Context { serial: true, ..c }, &v);
        assert_eq!(find(&f, "MAV_1_CONFIG").severity, Severity::Unsafe);
    }

    #[test]
    fn px4_bad_values_name_the_value_to_set() {
        let c = ctx(AutopilotKind::Px4);
        let mut v = px4_sih();
        v.insert("COM_RC_IN_MODE".into(), Some(4.0));
        v.insert("COM_OF_LOSS_T".into(), Some(5.0));
        v.insert("COM_OBL_RC_ACT".into(), Some(6.0));
        v.insert("MPC_THR_HOVER".into(), Some(0.5));
        let f = judge(&c, &v);
        let rc = find(&f, "COM_RC_IN_MODE");
        assert_eq!(
            (rc.severity, rc.set.as_str(), rc.read.as_str()),
            (Severity::Unsafe, "0", "4")
        );
        let t = find(&f, "COM_OF_LOSS_T");
        assert_eq!((t.severity, t.set.as_str()), (Severity::Unsafe, "0.5"));
        assert!(t.why.contains("5 s"), "{}", t.why);
        assert_eq!(find(&f, "COM_OBL_RC_ACT").set, "4");
        assert_eq!(find(&f, "MPC_THR_HOVER").severity, Severity::Advisory);
        v.insert("COM_OF_LOSS_T".into(), Some(0.0));
        assert_eq!(
            find(&judge(&c, &v), "COM_OF_LOSS_T").severity,
            Severity::Blocks
        );
        v.insert("COM_OF_LOSS_T".into(), Some(0.2));
        assert_eq!(
            find(&judge(&c, &v), "COM_OF_LOSS_T").severity,
            Severity::Advisory
        );
    }

    #[test]
    fn px4_onboard_instance_rate_and_baud() {
        let c = Context {
            serial: true,
            ..ctx(AutopilotKind::Px4)
        };
        let mut v = px4_sih();
        v.insert("MAV_0_CONFIG".into(), Some(101.0));
        v.insert("MAV_1_CONFIG".into(), Some(102.0));
        // The baud of the onboard instance's port is read next.
        assert!(wanted(&c, &v).contains(&"SER_TEL2_BAUD".to_string()));
        assert!(!wanted(&c, &v).contains(&"SER_TEL1_BAUD".to_string()));
        v.insert("SER_TEL2_BAUD".into(), Some(921600.0));
        let f = judge(&c, &v);
        assert_eq!(find(&f, "MAV_1_MODE").severity, Severity::Ok);
        assert_eq!(
            find(&f, "MAV_1_RATE").severity,
            Severity::Ok,
            "921600 / 20 = 46080 B/s"
        );
        v.insert("SER_TEL2_BAUD".into(), Some(57600.0));
        let r = judge(&c, &v);
        let r = find(&r, "MAV_1_RATE");
        assert_eq!(r.severity, Severity::Blocks, "57600 / 20 = 2880 B/s");
        v.insert("MAV_1_RATE".into(), Some(1200.0));
        v.insert("SER_TEL2_BAUD".into(), Some(921600.0));
        assert_eq!(
            find(&judge(&c, &v), "MAV_1_RATE").severity,
            Severity::Blocks
        );
        v.insert("MAV_1_RATE".into(), Some(40000.0));
        assert_eq!(find(&judge(&c, &v), "MAV_1_RATE").severity, Severity::Ok);
        // TELEM 2 in Normal mode: no onboard instance.
        v.insert("MAV_1_MODE".into(), Some(0.0));
        let f = judge(&c, &v);
        let m = find(&f, "MAV_1_MODE");
        assert_eq!((m.severity, m.set.as_str()), (Severity::Unsafe, "2"));
        assert!(m.why.contains("TELEM 2"), "{}", m.why);
    }

    #[test]
    fn px4_motion_capture_needs_ekf2_to_fuse_it() {
        let c = Context {
            vicon: true,
            ..ctx(AutopilotKind::Px4)
        };
        let mut v = px4_sih();
        assert!(wanted(&c, &v).contains(&"EKF2_EV_CTRL".to_string()));
        v.insert("EKF2_EV_CTRL".into(), Some(0.0));
        v.insert("EKF2_HGT_REF".into(), Some(1.0));
        let f = judge(&c, &v);
        assert_eq!(find(&f, "EKF2_EV_CTRL").severity, Severity::Unsafe);
        assert_eq!(find(&f, "EKF2_EV_CTRL").set, "15");
        assert_eq!(find(&f, "EKF2_HGT_REF").severity, Severity::Advisory);
        v.insert("EKF2_EV_CTRL".into(), Some(15.0));
        v.insert("EKF2_HGT_REF".into(), Some(3.0));
        assert_eq!(
            worst(&judge(&c, &v)),
            Severity::Advisory,
            "only the SITL instances"
        );
        // Without forwarding, the EKF's sources are not ours to judge.
        let c = Context {
            forward: MocapForward::None,
            ..c
        };
        assert!(!wanted(&c, &v).contains(&"EKF2_EV_CTRL".to_string()));
    }

    /// ArduCopter SITL's answers (master 2025-09, the tools' parameter file).
    fn arducopter() -> Values {
        let mut v = values(&[
            ("GUID_OPTIONS", Some(8.0)),
            ("FS_GCS_ENABLE", Some(0.0)),
            ("MOT_THST_HOVER", Some(0.173)),
            ("ATC_ANGLE_BOOST", Some(0.0)),
            ("SERIAL1_PROTOCOL", Some(2.0)),
            ("SERIAL1_BAUD", Some(57.0)),
            ("SERIAL2_PROTOCOL", Some(2.0)),
            ("SERIAL2_BAUD", Some(57.0)),
            ("SERIAL3_PROTOCOL", Some(5.0)),
            ("SERIAL4_PROTOCOL", Some(5.0)),
        ]);
        for n in 5..=7 {
            v.insert(format!("SERIAL{n}_PROTOCOL"), Some(-1.0));
        }
        v
    }

    #[test]
    fn ardupilot_defaults_pass_and_bad_values_are_named() {
        let c = ctx(AutopilotKind::Ardupilot);
        let mut v = arducopter();
        assert!(
            wanted(&c, &v).iter().all(|n| v.contains_key(n)),
            "{:?}",
            wanted(&c, &v)
        );
        let f = judge(&c, &v);
        assert_eq!(worst(&f), Severity::Ok, "{f:#?}");
        v.insert("GUID_OPTIONS".into(), Some(0.0));
        v.insert("FS_GCS_ENABLE".into(), Some(1.0));
        let f = judge(&c, &v);
        let g = find(&f, "GUID_OPTIONS");
        assert_eq!((g.severity, g.set.as_str()), (Severity::Blocks, "8"));
        let fs = find(&f, "FS_GCS_ENABLE");
        assert_eq!((fs.severity, fs.set.as_str()), (Severity::Advisory, "5"));
        // Other GUID_OPTIONS bits are kept in the value to set.
        v.insert("GUID_OPTIONS".into(), Some(1.0));
        assert_eq!(find(&judge(&c, &v), "GUID_OPTIONS").set, "9");
        // Over a serial link, 57600 baud is too slow for 50 Hz streams.
        let s = Context {
            serial: true,
            ..c.clone()
        };
        let f = judge(&s, &v);
        assert_eq!(find(&f, "SERIAL1_BAUD").severity, Severity::Advisory);
        assert_eq!(find(&f, "SERIAL1_BAUD").set, "921");
        assert!(find(&f, "SERIAL1_BAUD").why.contains("57600 baud"));
        assert_eq!(
            find(&judge(&c, &v), "SERIAL1_BAUD").severity,
            Severity::Ok,
            "not serial"
        );
        assert_eq!(ardupilot_baud(921), 921_600);
        assert_eq!(ardupilot_baud(111), 111_100);
        assert_eq!(ardupilot_baud(1500), 1_500_000);
        assert_eq!(ardupilot_baud(250_000), 250_000);
        // No MAVLink port at all on a serial link blocks.
        for n in 1..=2 {
            v.insert(format!("SERIAL{n}_PROTOCOL"), Some(-1.0));
        }
        assert_eq!(
            find(&judge(&s, &v), "SERIAL2_PROTOCOL").severity,
            Severity::Blocks
        );
    }

    #[test]
    fn ardupilot_motion_capture_needs_external_nav() {
        let c = Context {
            vicon: true,
            ..ctx(AutopilotKind::Ardupilot)
        };
        let mut v = arducopter();
        // The stock sources: GPS (3) and baro (1), compass yaw (1); VISO_TYPE 0.
        for (n, x) in [
            ("VISO_TYPE", 0.0),
            ("EK3_SRC1_POSXY", 3.0),
            ("EK3_SRC1_VELXY", 3.0),
            ("EK3_SRC1_POSZ", 1.0),
            ("EK3_SRC1_YAW", 1.0),
        ] {
            v.insert(n.into(), Some(x));
        }
        v.insert("FS_GCS_ENABLE".into(), Some(1.0));
        let f = judge(&c, &v);
        for n in [
            "VISO_TYPE",
            "EK3_SRC1_POSXY",
            "EK3_SRC1_YAW",
            "FS_GCS_ENABLE",
        ] {
            assert_eq!(find(&f, n).severity, Severity::Unsafe, "{n}");
        }
        assert_eq!(find(&f, "EK3_SRC1_POSZ").severity, Severity::Advisory);
        assert_eq!(find(&f, "EK3_SRC1_VELXY").set, "6");
    }

    #[test]
    fn absent_parameters_are_said_not_fatal() {
        let c = ctx(AutopilotKind::Ardupilot);
        let mut v = arducopter();
        v.insert("GUID_OPTIONS".into(), None);
        let f = judge(&c, &v);
        let g = find(&f, "GUID_OPTIONS");
        assert_eq!(
            (g.severity, g.read.as_str()),
            (Severity::Advisory, "absent")
        );
    }
}
