//! Many vehicles stepped at once for training: eight per [`Lanes`] value (struct of arrays in
//! SIMD registers), lane groups spread over threads. Each lane runs exactly
//! [`model::substep`], the function the single vehicle runs, so a vehicle's trajectory is the
//! same bit for bit whichever way it is stepped. Each vehicle may fly its own numbers (mass,
//! motor lag, drag, rate loop: [`BatchSim::set_vehicle`]), one lane of the group's
//! [`Coefficients`].

use super::model::{self, Actuation, Coefficients, Command, RigidBody, VehicleParams};
use super::real::{Lanes, LANES};
use super::QuadState;

/// A batch of `len` vehicles: the switches, gravity and sub-step of `params` shared, the
/// numbers per vehicle (all `params`' until [`BatchSim::set_vehicle`]).
#[derive(Debug, Clone)]
pub struct BatchSim {
    pub params: VehicleParams,
    /// Each vehicle's own parameters and their coefficients (what [`BatchSim::quad_state`]
    /// reads, every vehicle every control step: built once per [`BatchSim::set_vehicle`]).
    vehicles: Vec<VehicleParams>,
    vehicle_coefficients: Vec<Coefficients<f64>>,
    coefficients: Vec<Coefficients<Lanes>>,
    groups: Vec<RigidBody<Lanes>>,
    commands: Vec<Command<Lanes>>,
    len: usize,
    threads: usize,
}

fn lane_get(x: &Lanes, i: usize) -> f64 {
    x.0[i]
}

impl BatchSim {
    /// `len` vehicles at rest at the origin with motors at hover thrust; `threads` workers
    /// (0 = all cores).
    pub fn new(params: VehicleParams, len: usize, threads: usize) -> Self {
        let groups_n = len.div_ceil(LANES);
        let hover = params.hover_thrust() / 4.0;
        let threads = if threads == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            threads
        };
        let zero = Command {
            thrust: Lanes([params.hover_thrust(); LANES]),
            rates: [Lanes([0.0; LANES]); 3],
        };
        let k1 = Coefficients::of(&params);
        let k = Coefficients::<Lanes>::splat(&k1);
        Self {
            groups: vec![RigidBody::<Lanes>::at_rest([0.0; 3], hover); groups_n],
            commands: vec![zero; groups_n],
            coefficients: vec![k; groups_n],
            vehicles: vec![params.clone(); len],
            vehicle_coefficients: vec![k1; len],
            params,
            len,
            threads,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Vehicle `i` as a scalar body.
    pub fn get(&self, i: usize) -> RigidBody<f64> {
        let g = &self.groups[i / LANES];
        let l = i % LANES;
        let a3 = |a: &[Lanes; 3]| [lane_get(&a[0], l), lane_get(&a[1], l), lane_get(&a[2], l)];
        let a4 = |a: &[Lanes; 4]| {
            [
                lane_get(&a[0], l),
                lane_get(&a[1], l),
                lane_get(&a[2], l),
                lane_get(&a[3], l),
            ]
        };
        RigidBody {
            p: a3(&g.p),
            q: a4(&g.q),
            v: a3(&g.v),
            w: a3(&g.w),
            motors: a4(&g.motors),
            rate_integral: a3(&g.rate_integral),
            rate_filter: model::RateFilter {
                rates: a3(&g.rate_filter.rates),
                last: a3(&g.rate_filter.last),
                accel: a3(&g.rate_filter.accel),
                held: a4(&g.rate_filter.held),
                phase: lane_get(&g.rate_filter.phase, l),
            },
        }
    }

    /// The parameters vehicle `i` flies.
    pub fn vehicle(&self, i: usize) -> &VehicleParams {
        &self.vehicles[i]
    }

    /// Vehicle `i` flies `p` from the next [`Self::advance`] on. Only its numbers count: the
    /// switches (`motor_lag`, `drag`, `rate_controller`), gravity and the sub-step stay the
    /// batch's, so a `p` that differs from `self.params` in them is refused.
    pub fn set_vehicle(&mut self, i: usize, p: &VehicleParams) -> Result<(), String> {
        let b = &self.params;
        if (p.motor_lag, p.drag, p.rate_controller) != (b.motor_lag, b.drag, b.rate_controller)
            || p.gravity != b.gravity
            || p.substep != b.substep
        {
            return Err(format!(
                "vehicle {i}: the model switches, gravity and sub-step are the batch's; only \
                 the vehicle's numbers may differ"
            ));
        }
        let c = Coefficients::of(p);
        let k = &mut self.coefficients[i / LANES];
        let l = i % LANES;
        let put = |dst: &mut Lanes, x: f64| dst.0[l] = x;
        put(&mut k.inv_mass, c.inv_mass);
        put(&mut k.lever, c.lever);
        put(&mut k.inv_lever, c.inv_lever);
        put(&mut k.kappa, c.kappa);
        put(&mut k.inv_kappa, c.inv_kappa);
        put(&mut k.inv_motor_tau, c.inv_motor_tau);
        put(&mut k.gyro_feedforward, c.gyro_feedforward);
        put(&mut k.gyro_alpha, c.gyro_alpha);
        put(&mut k.gyro_keep, c.gyro_keep);
        put(&mut k.dgyro_alpha, c.dgyro_alpha);
        put(&mut k.dgyro_keep, c.dgyro_keep);
        put(&mut k.i_factor_per_rate, c.i_factor_per_rate);
        put(&mut k.px4_allocation, c.px4_allocation);
        put(&mut k.thrust_response, c.thrust_response);
        put(&mut k.loop_h, c.loop_h);
        put(&mut k.inv_loop_h, c.inv_loop_h);
        for a in 0..3 {
            put(&mut k.inertia[a], c.inertia[a]);
            put(&mut k.drag[a], c.drag[a]);
            put(&mut k.rate_kp[a], c.rate_kp[a]);
            put(&mut k.rate_ki[a], c.rate_ki[a]);
            put(&mut k.rate_kd[a], c.rate_kd[a]);
            put(&mut k.rate_int_lim[a], c.rate_int_lim[a]);
        }
        for m in 0..4 {
            put(&mut k.motor_max[m], c.motor_max[m]);
        }
        self.vehicles[i] = p.clone();
        self.vehicle_coefficients[i] = c;
        Ok(())
    }

    /// Overwrite vehicle `i`.
    pub fn set(&mut self, i: usize, b: &RigidBody<f64>) {
        let g = &mut self.groups[i / LANES];
        let l = i % LANES;
        for k in 0..3 {
            g.p[k].0[l] = b.p[k];
            g.v[k].0[l] = b.v[k];
            g.w[k].0[l] = b.w[k];
            g.rate_integral[k].0[l] = b.rate_integral[k];
            g.rate_filter.rates[k].0[l] = b.rate_filter.rates[k];
            g.rate_filter.last[k].0[l] = b.rate_filter.last[k];
            g.rate_filter.accel[k].0[l] = b.rate_filter.accel[k];
        }
        for k in 0..4 {
            g.q[k].0[l] = b.q[k];
            g.motors[k].0[l] = b.motors[k];
            g.rate_filter.held[k].0[l] = b.rate_filter.held[k];
        }
        g.rate_filter.phase.0[l] = b.rate_filter.phase;
    }

    /// Set the flight-controller command of vehicle `i` for the next [`Self::advance`].
    pub fn set_command(&mut self, i: usize, cmd: &Command<f64>) {
        let c = &mut self.commands[i / LANES];
        let l = i % LANES;
        c.thrust.0[l] = cmd.thrust;
        for k in 0..3 {
            c.rates[k].0[l] = cmd.rates[k];
        }
    }

    /// The controller-facing state of vehicle `i` at time `t`.
    pub fn quad_state(&self, i: usize, t: f64) -> QuadState {
        self.get(i)
            .quad_state_with(&self.vehicles[i], &self.vehicle_coefficients[i], t)
    }

    /// Advance every vehicle by `substeps` sub-steps under its command.
    pub fn advance(&mut self, substeps: usize) {
        let params = &self.params;
        let n_groups = self.groups.len();
        if n_groups == 0 {
            return;
        }
        let threads = self.threads.min(n_groups).max(1);
        let per = n_groups.div_ceil(threads);
        let run = |bodies: &mut [RigidBody<Lanes>],
                   cmds: &[Command<Lanes>],
                   coefficients: &[Coefficients<Lanes>]| {
            advance_groups(params, coefficients, bodies, cmds, substeps)
        };
        if threads == 1 {
            run(&mut self.groups, &self.commands, &self.coefficients);
            return;
        }
        std::thread::scope(|s| {
            for ((bodies, cmds), ks) in self
                .groups
                .chunks_mut(per)
                .zip(self.commands.chunks(per))
                .zip(self.coefficients.chunks(per))
            {
                s.spawn(move || run(bodies, cmds, ks));
            }
        });
    }
}

crate::cpu::multiversion! {
    /// Advance each lane group by `substeps` sub-steps under its command: the hot loop of the
    /// training rollout, compiled for AVX-512 / AVX2 + FMA / baseline and picked at run time
    /// (every function it calls is `#[inline(always)]`, so all of it gets the wide vectors).
    fn advance_groups(
        params: &VehicleParams,
        coefficients: &[Coefficients<Lanes>],
        bodies: &mut [RigidBody<Lanes>],
        cmds: &[Command<Lanes>],
        substeps: usize,
    ) {
        for ((b, c), k) in bodies.iter_mut().zip(cmds).zip(coefficients) {
            let act = Actuation::Rates(*c);
            for _ in 0..substeps {
                model::substep_with(params, k, b, &act);
            }
        }
    }
}
