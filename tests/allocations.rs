//! What the control loop allocates per tick, counted in a real flight: the daemon in-process
//! (`fly::start`) against a real `quadpilot sitl` over UDP, and a counting global allocator that
//! counts only the allocations made on the control thread (found by its name, `fly-control`,
//! in /proc). With the classical controller the loop's own code is all there is; with the
//! shipped policy tract's inference is added, and its per-call count is measured on its own.

mod fly_rig;

use fly_rig::*;
use quadpilot::fly;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicI32, AtomicU64, Ordering::Relaxed};
use std::time::Duration;

struct Counting;

/// The control thread's kernel thread id (-1 until found).
static CONTROL_TID: AtomicI32 = AtomicI32::new(-1);
/// Allocations (alloc, alloc_zeroed, realloc) made on the control thread.
static CONTROL_ALLOCS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    /// Allocations made on this thread (for tract's count, measured on the test thread).
    static MINE: Cell<u64> = const { Cell::new(0) };
}

fn note() {
    // SAFETY: gettid has no preconditions and allocates nothing.
    let tid = unsafe { libc::gettid() };
    if tid == CONTROL_TID.load(Relaxed) {
        CONTROL_ALLOCS.fetch_add(1, Relaxed);
    }
    let _ = MINE.try_with(|c| c.set(c.get() + 1));
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        note();
        unsafe { System.realloc(p, l, new) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// The kernel thread id of this process's thread named `name`.
fn thread_named(name: &str) -> Option<i32> {
    for e in std::fs::read_dir("/proc/self/task").ok()? {
        let e = e.ok()?;
        let comm = std::fs::read_to_string(e.path().join("comm")).unwrap_or_default();
        if comm.trim() == name {
            return e.file_name().to_str()?.parse().ok();
        }
    }
    None
}

/// The control thread's allocation count and the flight time of the last tick it finished,
/// read between two status reads of the same tick, so that no whole tick falls between them.
fn mark(d: &mut fly::Daemon) -> (u64, f64) {
    loop {
        let before = d.status().t;
        let allocs = CONTROL_ALLOCS.load(Relaxed);
        if d.status().t == before {
            return (allocs, before);
        }
    }
}

/// Hover in the task phase (a track task with a zero reference) and count the control
/// thread's allocations over `seconds` of flight time: (allocations, ticks).
fn count_in_flight(test: &str, controller: &str, seconds: f64) -> (u64, u64) {
    // One flight at a time: the control thread is found by its name and counted through one
    // global, so two tests flying at once could count each other's thread (seen once: the
    // policy test counted the classical flight's 0 allocations).
    static ONE_FLIGHT: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one = ONE_FLIGHT.lock().unwrap_or_else(|e| e.into_inner());
    let f = Flight::new(test);
    f.set("fly.controller", &format!("\"{controller}\""))
        .set("fly.task", "\"track\"")
        .set("fly.task_duration_s", "0.0")
        .set("fly.hover_timeout_s", "0.0")
        .set("fly.track_speed_mps", "[0.0, 0.0]");
    let mut sitl = f.sitl(&["--lockstep"], f.daemon_port);
    let args = fly::Args {
        config: Some(f.cfg.program()),
        ..fly::Args::default()
    };
    let loaded = quadpilot::program::load_fly(&args).expect("config");
    let period = 1.0 / loaded.vehicle.action.control_rate_hz;
    let mut d = fly::start(loaded, f.log_path()).expect("daemon starts");
    let limit = Duration::from_secs(30);
    let s = wait_for(&mut d, "the task", limit, |s| s.phase == "task");
    // One second into the task: every start-up buffer is made.
    wait_for(&mut d, "steady flight", limit, |x| x.t > s.t + 1.0);
    let tid = thread_named("fly-control").expect("the control thread by name");
    CONTROL_TID.store(tid, Relaxed);
    // The span starts after the tid is stored: the lockstep flight runs faster than real time,
    // so the ticks flown while /proc was read are not counted (seen in CI: 2.4 inferences).
    let (a0, t0) = mark(&mut d);
    wait_for(&mut d, "the counted span", limit, |x| x.t > t0 + seconds);
    let (a1, t1) = mark(&mut d);
    CONTROL_TID.store(-1, Relaxed);
    let _ = d.send(quadpilot::operator::command::Command::Land);
    let report = d.wait().expect("flight report");
    sitl.terminate(Duration::from_secs(5));
    assert!(report.ending.clean, "{:?}", report.ending);
    // The ticks the controller ran in the span, from the flight log: under load the loop may
    // skip a deadline, so the span's length over the period can count ticks that never ran.
    let log = flight_log(&f.log_path());
    // The log's name for a task flown by `controller` (the classical fallback is "classical").
    let flown_by = match controller {
        "policy" => "policy",
        _ => "classical-task",
    };
    let (t, who) = (log.f64s("t").unwrap(), log.strs("controller").unwrap());
    let ran = t
        .iter()
        .zip(&who)
        .filter(|(t, c)| **t > t0 && **t <= t1 && **c == flown_by)
        .count() as u64;
    let nominal = ((t1 - t0) / period).round() as u64;
    assert!(
        ran + ran / 10 >= nominal,
        "{ran} ticks ran of {nominal} the span's length holds"
    );
    (a1 - a0, ran)
}

#[test]
fn the_loops_own_code_allocates_nothing_per_tick() {
    let (allocs, ticks) = count_in_flight("alloc-classical", "classical", 10.0);
    println!("classical: {allocs} allocations on the control thread over {ticks} ticks");
    assert!(ticks >= 450, "{ticks} ticks counted");
    assert_eq!(allocs, 0, "the control loop allocated over {ticks} ticks");
}

#[test]
fn with_the_policy_a_tick_allocates_what_one_tract_inference_does() {
    // tract's own count per inference of the shipped policy, on this thread.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let vehicle =
        quadpilot::physics::QuadrotorFile::load(&root.join("config/quadrotor.toml")).unwrap();
    let mut policy = quadpilot::policy::OnnxPolicy::load(
        &root.join("policies/mtrl.onnx"),
        &quadpilot::policy::Expectations::for_vehicle(&vehicle),
    )
    .unwrap();
    let mut row = [0.0f32; quadpilot::tasks::observation_layout::INPUT_WIDTH];
    row[quadpilot::tasks::observation_layout::SHARED_OBS] = 1.0;
    for _ in 0..10 {
        policy.act(&row).unwrap();
    }
    let m0 = MINE.with(Cell::get);
    for _ in 0..100 {
        std::hint::black_box(policy.act(&row).unwrap());
    }
    let per_inference = (MINE.with(Cell::get) - m0) / 100;
    let (allocs, ticks) = count_in_flight("alloc-policy", "policy", 10.0);
    println!(
        "policy: {allocs} allocations on the control thread over {ticks} ticks; tract: \
         {per_inference} per inference"
    );
    assert!(ticks >= 450, "{ticks} ticks counted");
    assert!(
        per_inference > 0,
        "tract allocated nothing: the counter is broken"
    );
    // The span's two edges may each cut an inference, so up to two inferences either way; one allocation of the loop's own per tick would add
    // `ticks` (over 450) and fail this.
    assert!(
        allocs.abs_diff(per_inference * ticks) <= 2 * per_inference,
        "{allocs} allocations over {ticks} ticks, tract alone makes {}: the loop allocated \
         besides tract",
        per_inference * ticks
    );
}
