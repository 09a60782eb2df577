//! Hand-worked frame conversions (docs/DESIGN.md §4): a pitch-up, a yaw of 90 degrees, a climb, a
//! roll, accelerometer readings, Vicon Euler XYZ, and property checks that a converted attitude
//! moves every body vector to the same physical direction.

use nalgebra::{UnitQuaternion, Vector3};
use quadpilot::frames::*;
use quadpilot::physics::QuadState;
use rand::{Rng, SeedableRng};
use std::f64::consts::FRAC_PI_2;

fn close(a: &Vector3<f64>, b: &Vector3<f64>, tol: f64) -> bool {
    (a - b).norm() < tol
}

fn deg(x: f64) -> f64 {
    x.to_radians()
}

#[test]
fn positions_and_velocities_swap_axes_and_flip_z() {
    // A point 1 m east, 2 m north, 3 m up is 2 m north, 1 m east, 3 m below zero in NED.
    assert_eq!(
        enu_to_ned(&Vector3::new(1.0, 2.0, 3.0)),
        Vector3::new(2.0, 1.0, -3.0)
    );
    // A climb at 2 m/s is a negative down-velocity.
    assert_eq!(
        enu_to_ned(&Vector3::new(0.0, 0.0, 2.0)),
        Vector3::new(0.0, 0.0, -2.0)
    );
    assert_eq!(
        ned_to_enu(&Vector3::new(0.0, 0.0, -2.0)),
        Vector3::new(0.0, 0.0, 2.0)
    );
    assert_eq!(
        ned_to_enu(&enu_to_ned(&Vector3::new(-4.0, 5.5, 0.25))),
        Vector3::new(-4.0, 5.5, 0.25)
    );
}

#[test]
fn body_rates_flip_y_and_z() {
    // Roll right is +x in both; pitch up is -y in FLU and +y in FRD; yaw left (counter-clockwise
    // seen from above) is +z in FLU and -z in FRD.
    assert_eq!(
        flu_to_frd(&Vector3::new(0.1, 0.2, 0.3)),
        Vector3::new(0.1, -0.2, -0.3)
    );
    assert_eq!(
        frd_to_flu(&Vector3::new(0.1, -0.2, -0.3)),
        Vector3::new(0.1, 0.2, 0.3)
    );
}

#[test]
fn level_nose_east_is_yaw_90_in_ned() {
    let q_ned = quat_enu_flu_to_ned_frd(&UnitQuaternion::identity());
    let [r, p, y] = euler_ned_frd(&q_ned);
    assert!(r.abs() < 1e-12 && p.abs() < 1e-12, "{r} {p}");
    assert!((y - FRAC_PI_2).abs() < 1e-12, "yaw {y}");
    // Hand-worked: a yaw of +90 deg about down is (cos 45, 0, 0, sin 45).
    let w = quat_to_wxyz(&q_ned);
    let s = std::f64::consts::FRAC_1_SQRT_2;
    for (a, b) in w.iter().zip([s, 0.0, 0.0, s]) {
        assert!((a - b).abs() < 1e-12, "{w:?}");
    }
}

#[test]
fn yaw_90_in_enu_is_nose_north_and_identity_in_ned() {
    let q_enu = UnitQuaternion::from_euler_angles(0.0, 0.0, FRAC_PI_2);
    // Nose (body x) points north = ENU y.
    assert!(close(
        &(q_enu * Vector3::x()),
        &Vector3::new(0.0, 1.0, 0.0),
        1e-12
    ));
    let q_ned = quat_enu_flu_to_ned_frd(&q_enu);
    assert!(q_ned.angle() < 1e-12, "{q_ned:?}");
    let back = quat_ned_frd_to_enu_flu(&q_ned);
    assert!(back.angle_to(&q_enu) < 1e-12);
}

#[test]
fn pitch_up_10_degrees_nose_east() {
    // FLU: nose up is a negative rotation about body y (left).
    let q_enu = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -deg(10.0));
    let nose_enu = q_enu * Vector3::x();
    assert!(close(
        &nose_enu,
        &Vector3::new(deg(10.0).cos(), 0.0, deg(10.0).sin()),
        1e-12
    ));
    let q_ned = quat_enu_flu_to_ned_frd(&q_enu);
    let [r, p, y] = euler_ned_frd(&q_ned);
    assert!(r.abs() < 1e-9, "roll {r}");
    assert!((p - deg(10.0)).abs() < 1e-9, "pitch {p}");
    assert!((y - FRAC_PI_2).abs() < 1e-9, "yaw {y}");
    // The FRD nose in NED: 0 north, cos 10 east, -sin 10 down (i.e. up).
    assert!(close(
        &(q_ned * Vector3::x()),
        &Vector3::new(0.0, deg(10.0).cos(), -deg(10.0).sin()),
        1e-12
    ));
}

#[test]
fn roll_right_10_degrees_nose_north() {
    let q_ned = quat_from_euler_ned_frd(deg(10.0), 0.0, 0.0);
    // Right wing (FRD +y) points east and down.
    assert!(close(
        &(q_ned * Vector3::y()),
        &Vector3::new(0.0, deg(10.0).cos(), deg(10.0).sin()),
        1e-12
    ));
    let q_enu = quat_ned_frd_to_enu_flu(&q_ned);
    // Right wing is FLU -y; in ENU east = x and down = -z.
    assert!(close(
        &(q_enu * -Vector3::y()),
        &Vector3::new(deg(10.0).cos(), 0.0, -deg(10.0).sin()),
        1e-12
    ));
    let (roll, _, yaw) = q_enu.euler_angles();
    assert!((roll - deg(10.0)).abs() < 1e-9 && (yaw - FRAC_PI_2).abs() < 1e-9);
}

#[test]
fn converted_attitudes_move_body_vectors_to_the_same_place() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    for _ in 0..500 {
        let axis = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let q = UnitQuaternion::from_scaled_axis(axis * 3.0);
        let b = Vector3::new(
            rng.random_range(-2.0..2.0),
            rng.random_range(-2.0..2.0),
            rng.random_range(-2.0..2.0),
        );
        let q_ned = quat_enu_flu_to_ned_frd(&q);
        let via_ned = ned_to_enu(&(q_ned * flu_to_frd(&b)));
        assert!(close(&(q * b), &via_ned, 1e-12));
        assert!(quat_ned_frd_to_enu_flu(&q_ned).angle_to(&q) < 1e-9);
        assert!(q_ned.w >= 0.0);
    }
}

#[test]
fn accelerometer_reads_minus_g_at_rest_and_zero_in_free_fall() {
    let level = UnitQuaternion::identity();
    let f = specific_force_frd(&level, &Vector3::zeros(), 9.81);
    assert!(close(&f, &Vector3::new(0.0, 0.0, -9.81), 1e-12), "{f}");
    let f = specific_force_frd(&level, &Vector3::new(0.0, 0.0, -9.81), 9.81);
    assert!(f.norm() < 1e-12);
    // Climbing at +2 m/s^2 while level: the accelerometer feels 11.81 up (FRD -z).
    let f = specific_force_frd(&level, &Vector3::new(0.0, 0.0, 2.0), 9.81);
    assert!(close(&f, &Vector3::new(0.0, 0.0, -11.81), 1e-12), "{f}");
    // Round trip for a tilted vehicle.
    let q = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.0);
    let a = Vector3::new(1.0, -2.0, 0.5);
    let f = specific_force_frd(&q, &a, 9.81);
    assert!(close(&acc_enu_from_specific_force(&q, &f, 9.81), &a, 1e-12));
}

#[test]
fn vicon_euler_xyz_is_fixed_axes_x_then_y_then_z() {
    let (rx, ry, rz) = (0.1, 0.2, 0.3);
    let by_hand = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), rz)
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), ry)
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), rx);
    let q = quat_from_vicon_euler_xyz([rx, ry, rz]);
    assert!(q.angle_to(&by_hand) < 1e-12);
    let back = vicon_euler_xyz(&q);
    for (a, b) in back.iter().zip([rx, ry, rz]) {
        assert!((a - b).abs() < 1e-12, "{back:?}");
    }
    // A pure rz of 90 deg turns the object's x axis onto the world y axis.
    let q = quat_from_vicon_euler_xyz([0.0, 0.0, FRAC_PI_2]);
    assert!(close(&(q * Vector3::x()), &Vector3::y(), 1e-12));
}

#[test]
fn mocap_worlds() {
    let p = Vector3::new(1.0, 2.0, 3.0);
    let q = UnitQuaternion::from_euler_angles(0.1, 0.0, 0.5);
    let (pe, qe) = mocap_to_enu_flu(&p, &q, MocapWorld::Zup);
    assert_eq!(pe, p);
    assert!(qe.angle_to(&q) < 1e-12);
    let (pn, qn) = enu_flu_to_mocap(&p, &q, MocapWorld::Ned);
    assert_eq!(pn, Vector3::new(2.0, 1.0, -3.0));
    let (pe, qe) = mocap_to_enu_flu(&pn, &qn, MocapWorld::Ned);
    assert!(close(&pe, &p, 1e-12) && qe.angle_to(&q) < 1e-12);
}

#[test]
fn ned_state_round_trip_and_signs() {
    let s = QuadState {
        t: 1.5,
        p: Vector3::new(1.0, 2.0, 3.0),
        q: UnitQuaternion::from_euler_angles(0.2, -0.1, 0.7),
        v: Vector3::new(0.5, -0.5, 1.0),
        omega: Vector3::new(0.1, 0.2, 0.3),
        acc: Vector3::new(0.0, 0.0, 1.0),
    };
    let n = NedState::from_enu(&s);
    assert_eq!(n.v.z, -1.0, "climb is negative down-velocity");
    assert_eq!(n.omega, Vector3::new(0.1, -0.2, -0.3));
    assert_eq!(n.acc.z, -1.0);
    let back = n.to_enu();
    assert!(close(&back.p, &s.p, 1e-12) && close(&back.v, &s.v, 1e-12));
    assert!(back.q.angle_to(&s.q) < 1e-12);
    assert!(close(&back.omega, &s.omega, 1e-12) && close(&back.acc, &s.acc, 1e-12));
}

#[test]
fn corrupt_quaternions_are_refused() {
    assert!(quat_from_wxyz([f64::NAN, 0.0, 0.0, 0.0]).is_none());
    assert!(quat_from_wxyz([0.0, 0.0, 0.0, 0.0]).is_none());
    assert!(quat_from_wxyz([2.0, 0.0, 0.0, 0.0]).is_none());
    assert!(quat_from_wxyz([1.0, 0.0, 0.0, 0.001]).is_some());
}
