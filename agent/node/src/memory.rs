//! The process's own memory accounting.

/// The peak resident set of this process so far (`VmHWM` in `/proc/self/status`), in kB; `None`
/// where the system does not say (not Linux, no procfs).
pub fn peak_resident_kb() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    parse_vm_hwm_kb(&status)
}

/// Starts the peak over (Linux: `5` written to `/proc/self/clear_refs` sets `VmHWM` to what
/// is resident now); `false` where that cannot be done.
pub fn reset_peak_resident() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

fn parse_vm_hwm_kb(status: &str) -> Option<u64> {
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.trim_start_matches("VmHWM:")
        .trim()
        .strip_suffix("kB")?
        .trim()
        .parse()
        .ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_peak_from_the_status_file() {
        let status = "Name:\tcoloc-agent\nVmPeak:\t  123456 kB\nVmHWM:\t    5120 kB\nVmRSS:\t    4096 kB\n";
        assert_eq!(parse_vm_hwm_kb(status), Some(5120));
        assert_eq!(parse_vm_hwm_kb("VmRSS:\t 1 kB\n"), None);
        assert_eq!(parse_vm_hwm_kb("VmHWM:\t lots\n"), None);
        // This very process: a test binary holds at least a megabyte.
        if cfg!(target_os = "linux") {
            assert!(peak_resident_kb().is_some_and(|kb| kb > 1024));
        }
    }
}
