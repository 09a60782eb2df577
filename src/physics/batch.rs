//! Many vehicles stepped at once for training: eight per [`Lanes`] value (struct of arrays in
//! SIMD registers), lane groups spread over threads. Each lane runs exactly
//! [`model::substep`], the function the single vehicle runs, so a vehicle's trajectory is the
//! same bit for bit whichever way it is stepped.

use super::model::{self, Actuation, Command, RigidBody, VehicleParams};
use super::real::{Lanes, LANES};
use super::QuadState;

/// A batch of `len` vehicles with one shared parameter set.
#[derive(Debug, Clone)]
pub struct BatchSim {
    pub params: VehicleParams,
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
        Self {
            groups: vec![RigidBody::<Lanes>::at_rest([0.0; 3], hover); groups_n],
            commands: vec![zero; groups_n],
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
        }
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
        }
        for k in 0..4 {
            g.q[k].0[l] = b.q[k];
            g.motors[k].0[l] = b.motors[k];
        }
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
        self.get(i).quad_state(&self.params, t)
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
        let run = |bodies: &mut [RigidBody<Lanes>], cmds: &[Command<Lanes>]| {
            advance_groups(params, bodies, cmds, substeps)
        };
        if threads == 1 {
            run(&mut self.groups, &self.commands);
            return;
        }
        std::thread::scope(|s| {
            for (bodies, cmds) in self.groups.chunks_mut(per).zip(self.commands.chunks(per)) {
                s.spawn(move || run(bodies, cmds));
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
        bodies: &mut [RigidBody<Lanes>],
        cmds: &[Command<Lanes>],
        substeps: usize,
    ) {
        for (b, c) in bodies.iter_mut().zip(cmds) {
            let act = Actuation::Rates(*c);
            for _ in 0..substeps {
                model::substep(params, b, &act);
            }
        }
    }
}
