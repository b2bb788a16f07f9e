//! Lowering a thread's scheduling priority, so background work (the learner) gets the cores
//! only when the live path leaves them idle.

/// Sets the calling thread's nice value to 19, the lowest priority of the normal scheduler.
/// Threads it starts afterwards (ONNX Runtime's, the trainer's) inherit it. Linux only; on
/// other systems it reports that it did nothing.
pub fn lowest_for_this_thread() -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: `gettid` and `setpriority` take plain integers and touch no memory of ours;
        // with `PRIO_PROCESS` and a thread id, Linux sets that one thread's nice value.
        let rc = unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::setpriority(libc::PRIO_PROCESS, tid, 19)
        };
        if rc == 0 {
            Ok(())
        } else {
            Err(std::io::Error::last_os_error().to_string())
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err("thread priorities are only lowered on Linux".into())
    }
}

#[cfg(test)]
mod tests {
    /// The thread's nice value is 19 afterwards (read back from /proc), so is its child's, and
    /// the caller's is unchanged.
    #[cfg(target_os = "linux")]
    #[test]
    fn the_thread_and_its_children_run_at_nice_19() {
        fn nice_of(tid: String) -> i64 {
            let stat = std::fs::read_to_string(format!("/proc/self/task/{tid}/stat")).unwrap();
            // Field 19 (1-based) is the nice value; the name in parentheses may hold spaces.
            let after = &stat[stat.rfind(')').unwrap() + 2..];
            after.split(' ').nth(16).unwrap().parse().unwrap()
        }
        let tid = || std::fs::read_link("/proc/thread-self").unwrap().file_name().unwrap().to_string_lossy().into_owned();
        let main = tid();
        let before = nice_of(main.clone());
        let (me, child) = std::thread::spawn(move || {
            super::lowest_for_this_thread().unwrap();
            let me = tid();
            // Read while the thread runs: a finished thread leaves /proc.
            let child = std::thread::spawn(move || nice_of(tid())).join().unwrap();
            (nice_of(me), child)
        })
        .join()
        .unwrap();
        assert_eq!((me, child), (19, 19));
        assert_eq!(nice_of(main), before, "the caller's priority is left alone");
    }
}
