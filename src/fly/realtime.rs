//! Real-time scheduling for the control thread, best effort: a SCHED_FIFO priority (so a busy
//! companion computer cannot preempt the loop between a deadline and its setpoint) and locked
//! memory (so a page fault cannot stall a tick). Both need privileges (CAP_SYS_NICE,
//! CAP_IPC_LOCK or a suitable rlimit); without them the daemon says so once and flies with
//! normal scheduling.

/// Give the calling thread SCHED_FIFO at `priority` (1..=99); `Err` names why not.
pub fn set_fifo_priority(priority: u8) -> Result<(), String> {
    let param = libc::sched_param {
        sched_priority: priority as libc::c_int,
    };
    // SAFETY: plain syscall wrapper on the calling thread with a valid parameter struct.
    let r = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    if r == 0 {
        Ok(())
    } else {
        Err(format!(
            "SCHED_FIFO priority {priority} refused: {} (needs CAP_SYS_NICE or an rtprio limit)",
            std::io::Error::from_raw_os_error(r)
        ))
    }
}

/// Lock the process's current and future pages in RAM; `Err` names why not.
pub fn lock_memory() -> Result<(), String> {
    // SAFETY: mlockall takes flags only.
    let r = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if r == 0 {
        Ok(())
    } else {
        Err(format!(
            "locking memory refused: {} (needs CAP_IPC_LOCK or a memlock limit)",
            std::io::Error::last_os_error()
        ))
    }
}
