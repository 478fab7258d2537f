//! A group of agents stepped in lockstep in one process: the exchange that agent processes
//! perform over a transport (each fuses the summaries its peers published at the previous tick),
//! written once for every in-process user of it (the simulator's runner, the dataset
//! evaluations).

use crate::agent::Agent;
use crate::config::{AgentConfig, ConfigError};
use crate::inbox::{Delivery, Inbox};
use crate::output::AgentOutput;
use coloc_types::{BeliefSummary, SensorBatch, TagId, UserId};
use std::collections::{HashMap, VecDeque};

/// N agents and, for each cooperating one, the inbox its peers' summaries arrive in.
#[derive(Debug)]
pub struct Group {
    agents: Vec<Agent>,
    /// `None` for an agent without cooperation: it is handed no summaries.
    inboxes: Vec<Option<Inbox>>,
    /// The index of each agent by user.
    index: HashMap<UserId, usize>,
    peers: Peers,
    /// How many summaries per agent `peers.history` keeps: `delay_ticks + 1`, or none when
    /// every inbox takes every peer.
    keep: usize,
}

/// What an agent's step needs to know of the others to take up the peers it wants.
#[derive(Debug)]
struct Peers {
    users: Vec<UserId>,
    /// The index of the agent wearing each tag.
    wearer: HashMap<TagId, usize>,
    /// Local cooperation: each agent's last `keep` summaries, handed to an inbox that takes
    /// the agent up (a subscriber joining gets the publisher's recent samples).
    history: Vec<VecDeque<BeliefSummary>>,
}

impl Group {
    /// Builds every agent; each cooperating agent hears every other one, through `delivery`,
    /// or with local cooperation (`filter.peer_max_fused` > 0) the peers it wants at each step.
    pub fn new(configs: Vec<AgentConfig>, delivery: Delivery) -> Result<Self, ConfigError> {
        let users: Vec<UserId> = configs.iter().map(|c| c.user).collect();
        let inboxes = configs
            .iter()
            .map(|c| {
                c.cooperation.as_ref().map(|_| {
                    // A local agent's inbox takes its peers up as it hears them.
                    let peers: Vec<UserId> = if c.filter.peer_max_fused > 0 {
                        Vec::new()
                    } else {
                        users.iter().copied().filter(|u| *u != c.user).collect()
                    };
                    Inbox::new(c.user, &peers, delivery)
                })
            })
            .collect();
        let wearer = configs
            .iter()
            .enumerate()
            .flat_map(|(i, c)| {
                c.cooperation
                    .iter()
                    .flat_map(move |co| co.tags.iter().map(move |&t| (t, i)))
            })
            .collect();
        let index = users.iter().enumerate().map(|(i, &u)| (u, i)).collect();
        let history = vec![VecDeque::new(); configs.len()];
        let local = configs
            .iter()
            .any(|c| c.cooperation.is_some() && c.filter.peer_max_fused > 0);
        let agents = configs.into_iter().map(Agent::new).collect::<Result<_, _>>()?;
        Ok(Group {
            agents,
            inboxes,
            index,
            peers: Peers { users, wearer, history },
            keep: if local { delivery.delay_ticks as usize + 1 } else { 0 },
        })
    }

    /// The agents, in the order of the configurations.
    pub fn agents(&self) -> &[Agent] {
        &self.agents
    }

    /// One tick ending at `now_ns`: `batches[i]` is agent i's batch, `None` while its user is
    /// absent (it neither steps nor publishes). Every present agent first takes what its inbox
    /// delivers (the peers' summaries of earlier ticks, never this one's), then its own summary
    /// is posted to the inboxes that take its agent.
    pub fn step(&mut self, now_ns: u64, batches: &[Option<&SensorBatch>]) -> Vec<Option<AgentOutput>> {
        self.step_with(now_ns, batches, |steps| steps.into_iter().map(AgentStep::run).collect())
    }

    /// As [`Group::step`], the agents stepped by `run`: it gets every present agent's step, in
    /// order, and returns their outputs in that order. Each step depends on its own inputs
    /// only, so `run` may spread them over threads and the outputs are the same.
    pub fn step_with(
        &mut self,
        now_ns: u64,
        batches: &[Option<&SensorBatch>],
        run: impl FnOnce(Vec<AgentStep<'_>>) -> Vec<AgentOutput>,
    ) -> Vec<Option<AgentOutput>> {
        let peers = &self.peers;
        let steps: Vec<AgentStep<'_>> = self
            .agents
            .iter_mut()
            .zip(self.inboxes.iter_mut())
            .zip(batches)
            .filter_map(|((agent, inbox), batch)| {
                batch.map(|batch| AgentStep {
                    agent,
                    inbox: inbox.as_mut(),
                    batch,
                    now_ns,
                    peers,
                })
            })
            .collect();
        let present = steps.len();
        let mut stepped = run(steps).into_iter();
        assert_eq!(
            stepped.len(),
            present,
            "Group::step_with: `run` must return one output per step"
        );
        let outputs: Vec<Option<AgentOutput>> = batches
            .iter()
            .take(self.agents.len())
            .map(|b| b.and_then(|_| stepped.next()))
            .collect();
        let mut takes = Vec::new();
        for inbox in self.inboxes.iter_mut().flatten() {
            takes.clear();
            takes.extend(inbox.peers());
            for &peer in &takes {
                if let Some(o) = self.index.get(&peer).and_then(|&j| outputs.get(j)?.as_ref()) {
                    inbox.receive(o.summary.clone());
                }
            }
        }
        if self.keep > 0 {
            for (h, o) in self.peers.history.iter_mut().zip(&outputs) {
                if let Some(o) = o {
                    h.push_back(o.summary.clone());
                    if h.len() > self.keep {
                        h.pop_front();
                    }
                }
            }
        }
        outputs
    }

    /// Peer summaries the delivery's loss draw dropped so far, summed over the receivers.
    pub fn summaries_lost(&self) -> u64 {
        self.inboxes.iter().flatten().map(Inbox::lost).sum()
    }
}

/// One agent's step of a tick: the agent, its inbox, its batch.
#[derive(Debug)]
pub struct AgentStep<'a> {
    agent: &'a mut Agent,
    inbox: Option<&'a mut Inbox>,
    batch: &'a SensorBatch,
    now_ns: u64,
    peers: &'a Peers,
}

impl AgentStep<'_> {
    /// Takes up the peers the agent wants (local cooperation), delivers what its inbox holds
    /// for this tick and steps the agent.
    pub fn run(self) -> AgentOutput {
        let AgentStep {
            agent,
            mut inbox,
            batch,
            now_ns,
            peers,
        } = self;
        if let Some(wanted) = agent.wanted_peer_tags(batch)
            && let Some(inbox) = inbox.as_deref_mut()
        {
            let wanted: Vec<usize> = wanted.iter().filter_map(|t| peers.wearer.get(t).copied()).collect();
            take_up(inbox, &wanted, peers);
        }
        let delivered = inbox.map(|b| b.deliver(now_ns)).unwrap_or_default();
        agent.step(batch, &delivered)
    }
}

/// Makes `inbox` take exactly the agents `wanted`: a peer no longer wanted is forgotten, a new
/// one is taken up with what it published lately.
fn take_up(inbox: &mut Inbox, wanted: &[usize], peers: &Peers) {
    let users: Vec<UserId> = wanted.iter().map(|&j| peers.users[j]).collect();
    let gone: Vec<UserId> = inbox.peers().filter(|p| !users.contains(p)).collect();
    for p in gone {
        inbox.remove_peer(p);
    }
    for (&j, &u) in wanted.iter().zip(&users) {
        if inbox.add_peer(u) {
            for s in &peers.history[j] {
                inbox.receive(s.clone());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Cooperation, FilterConfig, Variant};
    use crate::floor_map::FloorMap;
    use crate::path_loss::PathLossModel;
    use coloc_types::RfidReading;
    use std::sync::Arc;

    const TICK_NS: u64 = 500_000_000;

    fn group(max_fused: usize) -> Group {
        let map = Arc::new(FloorMap::new(Vec::new(), [0.0, 0.0, 20.0, 20.0], 2.0).expect("map"));
        let model = PathLossModel {
            p0_dbm: -40.0,
            exponent: 2.0,
            sigma_db: 4.0,
        };
        let configs = (0..4)
            .map(|i| AgentConfig {
                user: UserId(i),
                variant: Variant::Rss,
                filter: FilterConfig {
                    particles: 200,
                    peer_max_fused: max_fused,
                    ..FilterConfig::default()
                },
                path_loss: model,
                anchors: vec![(TagId(1), [2.0, 2.0]), (TagId(2), [18.0, 18.0])],
                map: Arc::clone(&map),
                magnetic_north_map_rad: 0.0,
                seed: 3,
                cooperation: Some(Cooperation {
                    path_loss: model,
                    tags: vec![TagId(100 + i)],
                }),
                ranging: None,
                rss_floor_dbm: None,
            })
            .collect();
        Group::new(configs, Delivery::default()).expect("valid")
    }

    /// Tick k's batch of user `u`: both anchors, and user 0 hears peers 1 and 2 from the start
    /// and peer 3, the strongest, from tick 6 on; the others hear no peer.
    fn batch(u: u32, k: u64) -> SensorBatch {
        let stamp_ns = (k + 1) * TICK_NS;
        let mut heard = vec![(1, -52.0), (2, -52.0)];
        if u == 0 {
            heard.extend([(101, -50.0), (102, -60.0)]);
            if k >= 6 {
                heard.push((103, -45.0));
            }
        }
        SensorBatch {
            stamp_ns,
            rfid: heard
                .into_iter()
                .map(|(tag, rss)| RfidReading {
                    stamp_ns: stamp_ns - 1,
                    tag: TagId(tag),
                    rss_dbm: [Some(rss), Some(rss)],
                })
                .collect(),
            ..SensorBatch::default()
        }
    }

    /// User 0's (peer readings fused, unused readings) per tick.
    fn user0(max_fused: usize) -> Vec<(u32, u32)> {
        let mut g = group(max_fused);
        (0..10)
            .map(|k| {
                let batches: Vec<SensorBatch> = (0..4).map(|u| batch(u, k)).collect();
                let refs: Vec<Option<&SensorBatch>> = batches.iter().map(Some).collect();
                let o = g.step((k + 1) * TICK_NS, &refs).swap_remove(0).expect("present");
                (o.peer_updates, o.unused_readings)
            })
            .collect()
    }

    #[test]
    fn local_cooperation_takes_the_strongest_peers_heard_and_a_new_one_at_once() {
        // Every peer's summary: from tick 1 on (tick 0's summaries arrive at tick 1).
        let all = user0(0);
        assert_eq!(all[0], (0, 2));
        assert!(all[1..6].iter().all(|&c| c == (2, 0)), "{all:?}");
        assert!(all[6..].iter().all(|&c| c == (3, 0)), "{all:?}");
        // The two strongest: peers 1 and 2, then peer 3 replaces peer 2 at the tick it is first
        // heard (its summary of the tick before is handed over on taking it up).
        let local = user0(2);
        assert_eq!(local[0], (0, 2));
        assert!(local[1..6].iter().all(|&c| c == (2, 0)), "{local:?}");
        assert!(local[6..].iter().all(|&c| c == (2, 1)), "{local:?}");
    }
}
