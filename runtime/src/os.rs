//! What the service asks of the operating system: locked memory, a pinned real-time thread, and
//! signals. Each request returns an error text when it is not permitted; the service prints it as
//! a one-line warning and carries on (an RSU that runs without real-time priority still runs).

use std::sync::atomic::{AtomicBool, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);
static DUMP: AtomicBool = AtomicBool::new(false);

fn last_os_error() -> String {
    std::io::Error::last_os_error().to_string()
}

/// Locks the process's current and future pages in memory (no page faults on the hot path).
pub fn lock_memory() -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: mlockall takes flags only and has no memory-safety preconditions.
        let r = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if r == 0 {
            Ok(())
        } else {
            Err(format!("mlockall: {}", last_os_error()))
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err("memory locking is implemented for Linux only".into())
    }
}

/// The number of CPUs this process may run on.
pub fn cpu_count() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// The CPU for the RT thread: the highest this process may run on (from its affinity mask, so
/// `taskset` and cpusets are respected); `None` with a single CPU.
pub fn rt_cpu() -> Option<usize> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: `set` is a plain bit set that sched_getaffinity fills; the size passed is its
        // own size; pid 0 is the calling thread.
        let (r, set) = unsafe {
            let mut set: libc::cpu_set_t = core::mem::zeroed();
            let r = libc::sched_getaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &mut set);
            (r, set)
        };
        if r != 0 {
            return None;
        }
        let allowed: Vec<usize> = (0..libc::CPU_SETSIZE as usize)
            // SAFETY: `i` is below CPU_SETSIZE, the set's capacity.
            .filter(|&i| unsafe { libc::CPU_ISSET(i, &set) })
            .collect();
        (allowed.len() > 1).then(|| allowed[allowed.len() - 1])
    }
    #[cfg(not(target_os = "linux"))]
    {
        None
    }
}

/// Pins the calling thread to CPU `cpu`.
pub fn pin_current_thread(cpu: usize) -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        if cpu >= libc::CPU_SETSIZE as usize {
            return Err(format!("sched_setaffinity(cpu {cpu}): no such CPU"));
        }
        // SAFETY: `set` is a plain bit set initialised by CPU_ZERO before use; pid 0 is the
        // calling thread, and the size passed is the set's own size.
        let r = unsafe {
            let mut set: libc::cpu_set_t = core::mem::zeroed();
            libc::CPU_ZERO(&mut set);
            libc::CPU_SET(cpu, &mut set);
            libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set)
        };
        if r == 0 {
            Ok(())
        } else {
            Err(format!("sched_setaffinity(cpu {cpu}): {}", last_os_error()))
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = cpu;
        Err("thread pinning is implemented for Linux only".into())
    }
}

/// Gives the calling thread real-time FIFO priority `priority` (1–99).
pub fn set_realtime_priority(priority: i32) -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param {
            sched_priority: priority,
        };
        // SAFETY: `param` is a valid sched_param that outlives the call; pthread_self is always
        // a valid thread handle for the calling thread.
        let r =
            unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
        if r == 0 {
            Ok(())
        } else {
            Err(format!(
                "SCHED_FIFO priority {priority}: {}",
                std::io::Error::from_raw_os_error(r)
            ))
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = priority;
        Err("real-time priority is implemented for Linux only".into())
    }
}

/// Holds the CPUs out of deep idle states while it lives (Linux PM QoS: `/dev/cpu_dma_latency`
/// set to 0 µs), so a sleeping thread wakes in microseconds instead of the tens to hundreds a
/// halted (virtual) CPU takes. Costs power: idle CPUs poll.
#[derive(Debug)]
pub struct LowLatencyIdle {
    _file: std::fs::File,
}

/// Asks for [`LowLatencyIdle`].
pub fn hold_low_latency_idle() -> Result<LowLatencyIdle, String> {
    use std::io::Write;
    let path = "/dev/cpu_dma_latency";
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .map_err(|e| format!("{path}: {e}"))?;
    file.write_all(&0i32.to_ne_bytes())
        .map_err(|e| format!("{path}: {e}"))?;
    Ok(LowLatencyIdle { _file: file })
}

#[cfg(unix)]
extern "C" fn on_signal(sig: libc::c_int) {
    // Only atomic stores: async-signal-safe.
    if sig == libc::SIGUSR1 {
        DUMP.store(true, Ordering::SeqCst);
    } else {
        STOP.store(true, Ordering::SeqCst);
    }
}

/// Installs handlers: SIGINT and SIGTERM request a stop ([`stop_requested`]), SIGUSR1 a
/// telemetry dump ([`take_dump_request`]).
pub fn install_signal_handlers() -> Result<(), String> {
    #[cfg(unix)]
    {
        for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGUSR1] {
            // SAFETY: a zeroed sigaction is a valid "no flags, empty mask" value; the handler is
            // an `extern "C"` function that only stores to atomics, which is async-signal-safe.
            let r = unsafe {
                let mut sa: libc::sigaction = core::mem::zeroed();
                sa.sa_sigaction = on_signal as *const () as usize;
                libc::sigemptyset(&mut sa.sa_mask);
                libc::sigaction(sig, &sa, core::ptr::null_mut())
            };
            if r != 0 {
                return Err(format!("sigaction({sig}): {}", last_os_error()));
            }
        }
        Ok(())
    }
    #[cfg(not(unix))]
    {
        Err("signal handling is implemented for Unix only".into())
    }
}

/// Whether SIGINT or SIGTERM arrived.
pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// Whether SIGUSR1 arrived since the last call.
pub fn take_dump_request() -> bool {
    DUMP.swap(false, Ordering::SeqCst)
}

/// Sends SIGUSR1 to process `pid`: `rsu serve` prints its telemetry as a JSON line.
pub fn request_dump(pid: u32) -> Result<(), String> {
    send(pid, libc::SIGUSR1)
}

#[cfg(unix)]
fn send(pid: u32, sig: libc::c_int) -> Result<(), String> {
    // SAFETY: kill has no memory-safety preconditions.
    let r = unsafe { libc::kill(pid as libc::pid_t, sig) };
    if r == 0 {
        Ok(())
    } else {
        Err(format!("kill({pid}, {sig}): {}", last_os_error()))
    }
}

/// Sends SIGTERM to process `pid` (the SIL client stops the `rsu serve` it started this way, so
/// that the service prints its final telemetry).
pub fn terminate(pid: u32) -> Result<(), String> {
    #[cfg(unix)]
    {
        send(pid, libc::SIGTERM)
    }
    #[cfg(not(unix))]
    {
        let _ = pid;
        Err("signals are implemented for Unix only".into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refused_requests_are_errors_that_say_what_was_refused() {
        let e = set_realtime_priority(1_000).unwrap_err();
        assert!(e.contains("SCHED_FIFO priority 1000"), "{e}");
        let e = pin_current_thread(100_000).unwrap_err();
        assert!(e.contains("cpu 100000"), "{e}");
        let e = terminate(u32::MAX / 2).unwrap_err();
        assert!(e.contains("kill("), "{e}");
        assert!(cpu_count() >= 1);
        if let Some(c) = rt_cpu() {
            assert!(c >= 1 && c < cpu_count().max(c + 1));
        }
    }
}
