//! `quadpilot sim`: a short open-loop simulated flight printed as a table, to see the physics
//! at work without a controller or a link: take-off at 1.3 x hover thrust, hover thrust, then a
//! roll-rate pulse, all through the flight controller's rate loop.

use crate::physics::{Command, Quadrotor, QuadrotorFile};
use std::path::PathBuf;

/// Command-line arguments of `quadpilot sim`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Vehicle file (default: quadrotor.toml of the config directory).
    #[arg(long, value_name = "FILE")]
    pub vehicle: Option<PathBuf>,
    /// Flight length, s.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// Print a row every this many seconds.
    #[arg(long, default_value_t = 0.25)]
    pub every: f64,
}

pub fn run(args: Args) -> crate::Result<()> {
    if !(args.seconds > 0.0 && args.seconds <= 600.0) {
        anyhow::bail!("--seconds {}: allowed 0 < s <= 600", args.seconds);
    }
    if !(args.every > 0.0) {
        anyhow::bail!("--every {}: must be positive", args.every);
    }
    let path = args
        .vehicle
        .clone()
        .unwrap_or_else(|| crate::config::default_config_dir().join("quadrotor.toml"));
    let file = QuadrotorFile::load(&path)?;
    let params = file.params();
    let dt = file.control_dt();
    let hover = params.hover_thrust();
    let mut quad = Quadrotor::hovering_at(params, [0.0, 0.0, 1.0]);
    println!(
        "{:>6} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}  phase",
        "t[s]", "x[m]", "y[m]", "z[m]", "vz[m/s]", "roll[d]", "p[r/s]", "T[N]"
    );
    let mut next_print = 0.0;
    let steps = (args.seconds / dt).round() as usize;
    for k in 0..=steps {
        let t = k as f64 * dt;
        let (phase, cmd) = if t < 1.0 {
            (
                "climb",
                Command {
                    thrust: 1.3 * hover,
                    rates: [0.0; 3],
                },
            )
        } else if t < 2.0 || t >= 2.3 {
            (
                "hover",
                Command {
                    thrust: hover,
                    rates: [0.0; 3],
                },
            )
        } else if t < 2.15 {
            (
                "roll+",
                Command {
                    thrust: hover,
                    rates: [2.0, 0.0, 0.0],
                },
            )
        } else {
            (
                "roll-",
                Command {
                    thrust: hover,
                    rates: [-2.0, 0.0, 0.0],
                },
            )
        };
        if t + 1e-9 >= next_print {
            let s = quad.state();
            let (roll, _, _) = s.q.euler_angles();
            let thrust: f64 = quad.body.motors.iter().sum();
            println!(
                "{:>6.2} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.2} {:>8.3} {:>8.3}  {phase}",
                t,
                s.p.x,
                s.p.y,
                s.p.z,
                s.v.z,
                roll.to_degrees(),
                s.omega.x,
                thrust
            );
            next_print += args.every;
        }
        if k < steps {
            quad.step(&cmd, dt);
        }
    }
    Ok(())
}
