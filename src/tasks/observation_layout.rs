//! The observation layout, owned here and only here: the width of the shared observation, of
//! each task's own part, and the policy input row that [`pack_input`] makes of an observation
//! (`[shared obs | task obs, zero padded to MAX_TASK_OBS | task one-hot (N_TASKS)]`).
//! [`super::observe`] writes the observation; the policy, training and the exporter read these
//! widths from here (`policy::network` re-exports them for its users).

/// The shared observation's fields in order, `(name, width)` (docs/DESIGN.md §5): position,
/// the first two columns of R_WB, velocity, body rates, the previous action. The policy file
/// records them by these names.
pub const SHARED_FIELDS: [(&str, usize); 5] =
    [("p", 3), ("R~", 6), ("v", 3), ("omega_B", 3), ("a_prev", 4)];
/// Racing's own fields: the next gate's corners and the one after's, relative.
pub const RACING_FIELDS: [(&str, usize); 2] = [("dp1", 12), ("dp2", 12)];
/// Stabilize's own fields: the world-frame acceleration and the target height.
pub const STABILIZE_FIELDS: [(&str, usize); 2] = [("p_ddot_W", 3), ("z_d", 1)];
/// Track's own fields: the velocity reference and the world-frame acceleration.
pub const TRACK_FIELDS: [(&str, usize); 2] = [("v_d", 3), ("p_ddot_W", 3)];

const fn width(fields: &[(&str, usize)]) -> usize {
    let mut sum = 0;
    let mut i = 0;
    while i < fields.len() {
        sum += fields[i].1;
        i += 1;
    }
    sum
}

/// Width of the shared observation.
pub const SHARED_OBS: usize = width(&SHARED_FIELDS);
/// Width of racing's own observation.
pub const RACING_OBS: usize = width(&RACING_FIELDS);
/// Width of stabilize's own observation.
pub const STABILIZE_OBS: usize = width(&STABILIZE_FIELDS);
/// Width of track's own observation.
pub const TRACK_OBS: usize = width(&TRACK_FIELDS);
/// Longest task observation (racing's).
pub const MAX_TASK_OBS: usize = RACING_OBS;
/// Number of learned tasks (racing, stabilize, track): the width of the one-hot.
pub const N_TASKS: usize = 3;
/// Width of one policy input row.
pub const INPUT_WIDTH: usize = SHARED_OBS + MAX_TASK_OBS + N_TASKS;
/// The longest observation (racing's): a stack buffer of this size fits every task.
pub const MAX_OBS_LEN: usize = SHARED_OBS + MAX_TASK_OBS;

/// Pack an observation (`[shared | task obs]`, as [`super::observe`] writes it) into a policy
/// input row for task slot `task_index`. A slot past the one-hot leaves the row without one
/// (never panics); an observation longer than [`MAX_OBS_LEN`] is cut there.
pub fn pack_input(task_index: usize, obs: &[f32], row: &mut [f32; INPUT_WIDTH]) {
    row.fill(0.0);
    let n = obs.len().min(MAX_OBS_LEN);
    row[..n].copy_from_slice(&obs[..n]);
    if let Some(hot) = row.get_mut(MAX_OBS_LEN + task_index) {
        *hot = 1.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_widths_are_the_policy_files() {
        assert_eq!(
            (SHARED_OBS, RACING_OBS, STABILIZE_OBS, TRACK_OBS),
            (19, 24, 4, 6)
        );
    }

    #[test]
    fn input_row_is_observation_then_padding_then_one_hot() {
        assert_eq!(INPUT_WIDTH, 46, "the policy file's input width");
        let obs: Vec<f32> = (1..=(SHARED_OBS + STABILIZE_OBS))
            .map(|i| i as f32)
            .collect();
        let mut row = [f32::NAN; INPUT_WIDTH];
        pack_input(1, &obs, &mut row);
        assert_eq!(&row[..obs.len()], &obs[..]);
        assert!(row[obs.len()..MAX_OBS_LEN].iter().all(|&x| x == 0.0));
        assert_eq!(&row[MAX_OBS_LEN..], &[0.0, 1.0, 0.0]);
    }

    #[test]
    fn out_of_range_slot_and_long_observation_do_not_panic() {
        let obs = vec![2.0f32; INPUT_WIDTH + 5];
        let mut row = [0.0f32; INPUT_WIDTH];
        pack_input(N_TASKS, &obs, &mut row);
        assert!(row[..MAX_OBS_LEN].iter().all(|&x| x == 2.0));
        assert!(row[MAX_OBS_LEN..].iter().all(|&x| x == 0.0));
    }
}
