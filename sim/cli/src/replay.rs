//! `coloc-sim replay RECORDING.mcap SITE`: steps the filters of a recorded field run again, in
//! lockstep, and checks that they give the recorded estimates exactly.
//!
//! A field agent steps on each sensor batch with the newest peer summaries it holds, and its
//! estimate names them (`peer_summaries`: sender, the summary's seq, the stamp it used). Its
//! filter is pure and seeded, so the recorded batches (matched by stamp) and the recorded
//! summaries (matched by sender and seq, re-stamped as the agent used them) are all a replay
//! needs. Each agent is rebuilt as `coloc-agent --site SITE --id ID --variant V --seed S` built
//! it; every replayed estimate is compared with the recorded one through the same JSON encoding
//! (all but the step's wall time). A batch the agent never stepped (dropped, refused) has no
//! estimate and is skipped; an estimate whose batch or summaries the recording lacks stops that
//! agent's replay with a clear message.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use coloc_agent::{estimate_report, field_spec};
use coloc_filter::Variant;
use coloc_proto::{EstimateReport, Header, Message, MessageKey, Origin, decode, encode_json_into};
use coloc_types::{BeliefSummary, SensorBatch, UserId};

/// The options of `coloc-sim replay`.
#[derive(clap::Args, Debug)]
pub struct ReplayArgs {
    /// The MCAP file `coloc-sim monitor --record` wrote.
    recording: PathBuf,
    /// The site file the agents ran with.
    site: PathBuf,
    /// The agents' filter variant (as given to coloc-agent).
    #[arg(long, default_value = "pdr-map")]
    variant: Variant,
    /// The agents' seed (as given to coloc-agent).
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

/// What the recording holds of one agent.
#[derive(Default)]
struct Recorded {
    batches: Vec<SensorBatch>,
    estimates: Vec<EstimateReport>,
}

/// How one agent's replay went.
struct Outcome {
    replayed: usize,
    identical: usize,
    first_difference: Option<String>,
    stopped: Option<String>,
}

/// Every recorded summary by (sender, seq).
type Summaries = BTreeMap<(UserId, u64), BeliefSummary>;

/// The recording's messages per agent, and every summary.
fn read(path: &PathBuf) -> Result<(BTreeMap<UserId, Recorded>, Summaries)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let mut agents: BTreeMap<UserId, Recorded> = BTreeMap::new();
    let mut summaries = BTreeMap::new();
    let stream = mcap::MessageStream::new(&bytes).with_context(|| format!("{}: not an MCAP file", path.display()))?;
    for (i, m) in stream.enumerate() {
        let m = m.with_context(|| format!("{}: record {i}", path.display()))?;
        // The agent whose topic it is (`coloc/RUN/ID/STREAM`): a feeder's batches are sent by
        // the world, not by the agent.
        let Some(Ok(owner)) = m.channel.topic.split('/').nth(2).map(str::parse::<u32>) else {
            continue;
        };
        let owner = UserId(owner);
        let Ok((_, msg)) = decode(&m.data, &MessageKey::public()) else {
            // Refused by the agents too (the recording keeps what was sent, garbage included).
            continue;
        };
        match msg {
            Message::Sensors(s) if s.active => agents.entry(owner).or_default().batches.push(s.batch),
            Message::Estimate(e) => agents.entry(owner).or_default().estimates.push(e),
            Message::Belief(b) if b.user == owner => {
                summaries.insert((owner, b.seq), b);
            }
            _ => {}
        }
    }
    Ok((agents, summaries))
}

/// A report as its JSON estimate carries it (the form recorded), without the step's wall time.
fn as_recorded(report: &EstimateReport) -> Result<EstimateReport> {
    let msg = Message::Estimate(report.clone());
    let header = Header::for_message(&msg, Origin::Agent(report.estimate.user), 0, 0);
    let mut out = Vec::new();
    encode_json_into(&header, &msg, report.estimate.user, "replay", &mut out)?;
    match decode(&out, &MessageKey::public())?.1 {
        Message::Estimate(mut e) => {
            e.filter_ns = 0;
            Ok(e)
        }
        other => bail!("an estimate decoded as {other:?}"),
    }
}

fn replay_agent(args: &ReplayArgs, user: UserId, rec: &Recorded, summaries: &Summaries) -> Result<Outcome> {
    let (spec, _) = field_spec(&args.site, user.0, args.variant, args.seed)?;
    let mut agent = spec.build_agent()?;
    let mut out = Outcome {
        replayed: 0,
        identical: 0,
        first_difference: None,
        stopped: None,
    };
    let mut next_batch = 0;
    for (k, recorded) in rec.estimates.iter().enumerate() {
        let stamp = recorded.estimate.stamp_ns;
        let Some(offset) = rec.batches[next_batch..].iter().position(|b| b.stamp_ns == stamp) else {
            out.stopped = Some(format!(
                "estimate {k} (stamp {stamp} ns): its batch is not in the recording"
            ));
            break;
        };
        let batch = &rec.batches[next_batch + offset];
        next_batch += offset + 1;
        let mut peers = Vec::with_capacity(recorded.peer_summaries.len());
        for r in &recorded.peer_summaries {
            let Some(s) = summaries.get(&(r.agent, r.seq)) else {
                out.stopped = Some(format!(
                    "estimate {k}: summary {} of agent {} is not in the recording",
                    r.seq, r.agent.0
                ));
                return Ok(out);
            };
            peers.push(BeliefSummary {
                stamp_ns: r.stamp_ns,
                ..s.clone()
            });
        }
        let o = agent.step(batch, &peers);
        let replayed = as_recorded(&estimate_report(user, &o, &peers, 0, 0))?;
        let mut want = recorded.clone();
        want.filter_ns = 0;
        out.replayed += 1;
        if replayed == want {
            out.identical += 1;
        } else if out.first_difference.is_none() {
            out.first_difference = Some(format!(
                "estimate {k} (stamp {stamp} ns): recorded {:?}, replayed {:?}",
                want.estimate.position_m, replayed.estimate.position_m
            ));
        }
    }
    Ok(out)
}

pub fn replay(args: ReplayArgs) -> Result<()> {
    let (agents, summaries) = read(&args.recording)?;
    let with_estimates: Vec<_> = agents.iter().filter(|(_, r)| !r.estimates.is_empty()).collect();
    if with_estimates.is_empty() {
        bail!("{} holds no estimates to replay", args.recording.display());
    }
    println!(
        "replaying {} agents of {} (variant {}, seed {}), in lockstep",
        with_estimates.len(),
        args.recording.display(),
        args.variant.name(),
        args.seed
    );
    println!("{:<6}{:>10}{:>10}{:>10}", "agent", "estimates", "replayed", "identical");
    let mut all_identical = true;
    for (&user, rec) in with_estimates {
        let o = replay_agent(&args, user, rec, &summaries).with_context(|| format!("agent {}", user.0))?;
        println!(
            "{:<6}{:>10}{:>10}{:>10}",
            user.0,
            rec.estimates.len(),
            o.replayed,
            o.identical
        );
        for note in o.first_difference.iter().chain(&o.stopped) {
            println!("       {note}");
        }
        all_identical &= o.identical == rec.estimates.len();
    }
    if !all_identical {
        bail!(
            "the replay did not reproduce every recorded estimate (were the agents started with --variant {} --seed {} and this site?)",
            args.variant.name(),
            args.seed
        );
    }
    println!("every recorded estimate reproduced exactly");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_json_form_drops_only_the_wall_time() {
        let mut r = EstimateReport::default();
        r.estimate.user = UserId(3);
        r.estimate.position_m = [0.1 + 0.2, 1.0 / 3.0];
        r.estimate.credible90_m = 2.5;
        r.filter_ns = 99;
        let back = as_recorded(&r).expect("encodes");
        assert_eq!(
            back.estimate.position_m, r.estimate.position_m,
            "floats survive exactly"
        );
        assert_eq!(back.filter_ns, 0);
    }
}
