//! One seed: the world simulated once, every requested mode and variant run on it.

use crate::bound::bound_per_tick;
use crate::error::LabError;
use crate::fleet;
use crate::grid::TickGrid;
use crate::inproc::{run_agents, run_centralized};
use crate::job::Job;
use crate::mode::Mode;
use crate::outcome::SeedOutcome;
use crate::setup::RunSetup;
use coloc_world::simulate_on;

/// Runs every requested mode and variant on one simulated world. `progress` is called once per
/// finished (mode, variant).
pub fn run_seed(
    setup: &RunSetup<'_>,
    run: u32,
    seed: u64,
    progress: &(dyn Fn() + Sync),
) -> Result<SeedOutcome, LabError> {
    let sc = setup.sc;
    let started = std::time::Instant::now();
    let world = simulate_on(sc, &setup.map, seed, sc.run.duration_s, setup.agent_threads);
    let world_s = started.elapsed().as_secs_f64();
    let (mut bound_s, mut modes_s) = (0.0, 0.0);
    let grid = TickGrid::new(sc, &world);
    let mut outcomes = Vec::new();
    for &variant in setup.variants {
        let started = std::time::Instant::now();
        let individual_bound =
            (setup.modes.contains(&Mode::Individual)).then(|| bound_per_tick(setup, &world, &grid, variant, false));
        let cooperative_bound = (setup.modes.iter().any(|m| *m != Mode::Individual))
            .then(|| bound_per_tick(setup, &world, &grid, variant, true));
        bound_s += started.elapsed().as_secs_f64();
        for &mode in setup.modes {
            let bound = match mode {
                Mode::Individual => individual_bound.as_deref(),
                _ => cooperative_bound.as_deref(),
            }
            .unwrap_or_default();
            let job = Job {
                setup,
                world: &world,
                grid: &grid,
                bound,
                mode,
                variant,
                run,
                seed,
            };
            let started = std::time::Instant::now();
            let out = match mode {
                Mode::Centralized | Mode::Reference => run_centralized(&job)?,
                _ if setup.exec.transport.is_in_process() => run_agents(&job)?,
                _ => fleet::run_over_transport(&job)?,
            };
            modes_s += started.elapsed().as_secs_f64();
            outcomes.push(out);
            progress();
        }
    }
    Ok(SeedOutcome {
        run,
        seed,
        outcomes,
        steps_true: world.users.iter().map(|u| u.walk.steps()).sum(),
        world_s,
        bound_s,
        modes_s,
    })
}
