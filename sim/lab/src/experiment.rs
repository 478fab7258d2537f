//! `coloc-sim run` as a library call: calibrate, run every seed (in parallel), write the outputs.

use crate::error::LabError;
use crate::exec::Exec;
use crate::mode::Mode;
use crate::outcome::SeedOutcome;
use crate::output::{self, ExecSummary, PdrSummary, ResultEntry, Summary, Timing};
use crate::seed::run_seed;
use crate::setup::{RunSetup, calibrate};
use coloc_filter::Variant;
use coloc_world::Scenario;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

#[derive(Debug, Clone)]
pub struct RunOptions {
    pub runs: u32,
    pub seed: u64,
    pub out: PathBuf,
    /// Worker threads over seeds; the results do not depend on it.
    pub jobs: usize,
    pub variants: Vec<Variant>,
    pub modes: Vec<Mode>,
}

#[derive(Debug)]
pub struct RunReport {
    pub summary: Summary,
    pub outcomes: Vec<SeedOutcome>,
}

/// (mode, variant) runs that `run` completes, for a progress bar.
pub fn work_units(opts: &RunOptions) -> u64 {
    u64::from(opts.runs) * (opts.variants.len() * opts.modes.len()) as u64
}

/// Runs with every agent in this process (no transport).
pub fn run(sc: &Scenario, opts: &RunOptions, progress: &(dyn Fn() + Sync)) -> Result<RunReport, LabError> {
    run_with(sc, opts, &Exec::default(), progress)
}

/// Runs with the agents of the individual and decentralized modes where `exec` says (in this
/// process, as threads over `mem`, or as processes over iceoryx2 or zenoh).
pub fn run_with(
    sc: &Scenario,
    opts: &RunOptions,
    exec: &Exec,
    progress: &(dyn Fn() + Sync),
) -> Result<RunReport, LabError> {
    let started = Instant::now();
    let mut exec = exec.clone();
    let users: Vec<coloc_types::UserId> = sc.users.iter().map(|u| coloc_types::UserId(u.id)).collect();
    exec.prepare(&users)?;
    // Made before minutes of simulation are spent: it is also the check that `out` is writable.
    let staging = Staging::new(&opts.out)?;
    let exec = &exec;
    let map = Arc::new(sc.floor_map().map_err(LabError::Map)?);
    let radio = calibrate(sc, &map).map_err(LabError::Calibration)?;
    let jobs = opts.jobs.clamp(1, opts.runs.max(1) as usize);
    let setup = RunSetup {
        sc,
        map,
        radio,
        variants: &opts.variants,
        modes: &opts.modes,
        exec,
        // Threads the seeds leave idle step a seed's in-process agents.
        agent_threads: (opts.jobs / jobs).max(1),
    };
    let mut outcomes: Vec<SeedOutcome> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..jobs)
            .map(|w| {
                let setup = &setup;
                s.spawn(move || {
                    (0..opts.runs)
                        .filter(|r| *r as usize % jobs == w)
                        .map(|r| run_seed(setup, r, opts.seed + u64::from(r), progress))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect::<Result<Vec<_>, _>>()
    })?;
    outcomes.sort_by_key(|o| o.run);

    let results: Vec<ResultEntry> = output::results(&outcomes, &opts.modes, &opts.variants, sc);
    let out = &staging.dir;
    let rows = outcomes
        .iter()
        .flat_map(|o| o.outcomes.iter().flat_map(|v| v.rows.iter().copied()));
    let csv = out.join("errors.csv");
    write(&csv, output::errors_csv(rows))?;
    output::write_plots(out, sc, &outcomes, &opts.modes, &opts.variants)?;
    let wall_s = started.elapsed().as_secs_f64();
    let simulated_s = f64::from(opts.runs) * sc.run.duration_s;
    let (calibration, peer_calibration) = output::calibration_summaries(&radio);
    let summary = Summary {
        scenario: sc.name.clone(),
        seed: opts.seed,
        runs: opts.runs,
        transport: exec.transport.name(),
        exec: ExecSummary::new(exec, sc.run.tick_s),
        calibration,
        peer_calibration,
        results,
        incomplete: output::incomplete(&outcomes, exec.max_missing_fraction),
        pdr: PdrSummary {
            steps_true: outcomes.iter().map(|o| o.steps_true).sum(),
            steps_detected: outcomes
                .iter()
                .filter_map(|o| o.outcomes.first())
                .map(|v| v.steps_detected)
                .sum(),
        },
        timing: Timing {
            wall_s,
            simulated_s,
            realtime_factor: simulated_s / wall_s,
            threads: jobs * setup.agent_threads,
            world_s: outcomes.iter().map(|o| o.world_s).sum(),
            bound_s: outcomes.iter().map(|o| o.bound_s).sum(),
            modes_s: outcomes.iter().map(|o| o.modes_s).sum(),
        },
    };
    let json = out.join("summary.json");
    write(
        &json,
        serde_json::to_string_pretty(&summary).map_err(LabError::Json)? + "\n",
    )?;
    staging.move_into(&opts.out)?;
    Ok(RunReport { summary, outcomes })
}

/// A folder inside the output folder that the outputs are written to first and moved out of
/// once all of them were written: a write failing midway leaves the previous outputs whole,
/// never a new errors.csv beside an old summary.json. Removed when dropped.
struct Staging {
    dir: PathBuf,
}

impl Staging {
    fn new(out: &std::path::Path) -> Result<Self, LabError> {
        let dir = out.join(format!(".coloc-partial-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).map_err(|source| LabError::Io {
            what: "creating",
            path: dir.clone(),
            source,
        })?;
        Ok(Staging { dir })
    }

    /// Moves every file into `out` (a rename each, within one file system).
    fn move_into(&self, out: &std::path::Path) -> Result<(), LabError> {
        let io = |what, path: PathBuf| move |source| LabError::Io { what, path, source };
        for entry in std::fs::read_dir(&self.dir).map_err(io("reading", self.dir.clone()))? {
            let from = entry.map_err(io("reading", self.dir.clone()))?.path();
            let to = out.join(from.file_name().unwrap_or_default());
            std::fs::rename(&from, &to).map_err(io("moving into place", to.clone()))?;
        }
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn write(path: &std::path::Path, text: String) -> Result<(), LabError> {
    std::fs::write(path, text).map_err(|source| LabError::Io {
        what: "writing",
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::Staging;

    #[test]
    fn outputs_reach_the_folder_together_or_not_at_all() {
        let out = std::env::temp_dir().join(format!("coloc-staging-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        std::fs::create_dir_all(&out).unwrap();
        std::fs::write(out.join("summary.json"), "old").unwrap();
        // A run whose writing fails after errors.csv: nothing of it reaches the folder.
        let failed = Staging::new(&out).unwrap();
        std::fs::write(failed.dir.join("errors.csv"), "new").unwrap();
        drop(failed);
        let names = |d: &std::path::Path| {
            let mut v: Vec<String> = std::fs::read_dir(d)
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect();
            v.sort();
            v
        };
        assert_eq!(names(&out), ["summary.json"]);
        let done = Staging::new(&out).unwrap();
        for f in ["errors.csv", "summary.json"] {
            std::fs::write(done.dir.join(f), "new").unwrap();
        }
        done.move_into(&out).unwrap();
        drop(done);
        assert_eq!(names(&out), ["errors.csv", "summary.json"]);
        assert_eq!(std::fs::read_to_string(out.join("summary.json")).unwrap(), "new");
        std::fs::remove_dir_all(&out).unwrap();
    }
}
