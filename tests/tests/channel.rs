//! The radio channel's faults over real processes, real SUMO and real Zenoh: loss,
//! bursts, delay, cuts and partitions, each as the run must show it — beacons dropped
//! and discarded where the channel says, the run going on, the same bytes for the same
//! seed and channel.

use anyhow::Result;
use convoy_e2e::*;

fn n(v: &serde_json::Value) -> u64 {
    v.as_u64().unwrap_or(0)
}

fn sum(map: &serde_json::Value) -> u64 {
    map.as_object()
        .map_or(0, |m| m.values().map(n).sum::<u64>())
}

/// Runs `rules`, avoid, 20 environment vehicles, seed 1, with `channel` flags.
fn run(name: &str, channel: &[&str]) -> Result<(std::path::PathBuf, serde_json::Value)> {
    let out = temp_dir(name);
    let mut args = vec!["--llm", "rules", "--env-vehicles", "20", "--seed", "1"];
    args.extend_from_slice(channel);
    let (code, stdout, stderr) = run_to_end(&args, &out)?;
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let s = summary(&out)?;
    assert_ne!(s["verdict"], "aborted", "{s}");
    Ok((out, s))
}

/// The share of in-range beacons the channel dropped.
fn dropped_share(s: &serde_json::Value) -> f64 {
    let (d, x) = (sum(&s["beacons_delivered"]), sum(&s["beacons_dropped"]));
    x as f64 / (d + x).max(1) as f64
}

#[test]
fn independent_loss_drops_its_share_and_agents_discard_what_was_dropped() -> Result<()> {
    let (out, s) = run("loss", &["--loss", "0.3"])?;
    let share = dropped_share(&s);
    assert!((0.26..0.34).contains(&share), "dropped {share}: {s}");
    // Every dropped beacon still crossed Zenoh: the agents' gates threw it away.
    assert!(
        sum(&s["beacons_discarded"]) >= sum(&s["beacons_dropped"]),
        "{s}"
    );
    assert_eq!(s["channel"]["loss"], 0.3);
    assert_eq!(
        s["beacons_missed"], 0,
        "a delivered beacon that never came: {s}"
    );
    // Same seed, same channel: the same bytes.
    let (again, _) = run("loss-again", &["--loss", "0.3"])?;
    assert!(
        std::fs::read(out.join("steps.csv"))? == std::fs::read(again.join("steps.csv"))?,
        "the same seed and channel gave another steps.csv"
    );
    Ok(())
}

#[test]
fn a_dropped_beacon_is_absent_for_the_agent() -> Result<()> {
    // Every beacon lost: nobody ever hears anybody, though every beacon crosses Zenoh.
    let (out, s) = run("loss-all", &["--loss", "1"])?;
    assert_eq!(sum(&s["beacons_delivered"]), 0, "{s}");
    assert!(sum(&s["beacons_discarded"]) > 0, "{s}");
    let decisions = std::fs::read_to_string(out.join("decisions.jsonl"))?;
    let mut lines = 0;
    for line in decisions.lines() {
        let d: serde_json::Value = serde_json::from_str(line)?;
        let neighbours = d["scene"]["neighbours"].as_array().map_or(0, Vec::len);
        assert_eq!(
            neighbours, 0,
            "a neighbour heard through a lost beacon: {line}"
        );
        lines += 1;
    }
    assert!(lines > 0);
    // Without V2V the convoy has no formation: position errors are all zero (no
    // neighbours), but the CAVs still see each other and do not collide.
    assert_ne!(s["verdict"], "collision", "{s}");
    Ok(())
}

#[test]
fn bursts_lose_about_their_mean() -> Result<()> {
    // 20 % mean loss in bursts of 0.5 s (20 beacons).
    let (_, s) = run("burst", &["--burst", "0.0125,0.05"])?;
    let share = dropped_share(&s);
    assert!((0.08..0.35).contains(&share), "dropped {share}: {s}");
    assert_eq!(s["channel"]["burst"]["p_bg"], 0.05);
    Ok(())
}

#[test]
fn a_delay_drops_nothing_and_the_agents_wait_for_no_beacon() -> Result<()> {
    let (out, s) = run("delay", &["--delay", "3"])?;
    assert_eq!(sum(&s["beacons_dropped"]), 0, "{s}");
    assert!(sum(&s["beacons_delivered"]) > 0, "{s}");
    assert_eq!(s["beacons_missed"], 0, "{s}");
    assert_eq!(s["degraded"], false, "{s}");
    // Older beacons steer the convoy: another trajectory than with no delay.
    let (plain, _) = run("delay-none", &[])?;
    assert!(std::fs::read(out.join("steps.csv"))? != std::fs::read(plain.join("steps.csv"))?);
    Ok(())
}

#[test]
fn a_cut_of_the_lead_isolates_it_for_its_window() -> Result<()> {
    // The lead at 2 s, cut for 1 s: 40 beacon steps with none in or out.
    let (_, s) = run("cut", &["--cut", "lead@2+1"])?;
    let dropped = &s["beacons_dropped"];
    let (lead, most) = dropped
        .as_object()
        .and_then(|m| m.iter().max_by_key(|(_, v)| n(v)))
        .map(|(k, v)| (k.clone(), n(v)))
        .unwrap_or_default();
    // As a receiver it lost every in-range sender's 40 beacons; the others one each.
    assert!(most >= 40 * 3, "{lead} dropped {most}: {s}");
    assert!(sum(dropped) >= 2 * most, "{s}");
    assert_ne!(s["verdict"], "collision", "{s}");
    Ok(())
}

#[test]
fn a_partition_splits_the_convoy_for_its_window() -> Result<()> {
    let (_, s) = run("partition", &["--partition", "veh1,veh2,veh3,veh4@2+1"])?;
    let dropped = &s["beacons_dropped"];
    for v in ["veh1", "veh4", "veh5", "veh8"] {
        assert!(n(&dropped[v]) > 0, "{v} lost nothing: {s}");
    }
    assert_ne!(s["verdict"], "collision", "{s}");
    Ok(())
}

#[test]
fn channel_flags_are_checked() -> Result<()> {
    for (flags, why) in [
        (vec!["--loss", "1.5"], "channel.loss"),
        (vec!["--cut", "veh9@1+1"], "veh9"),
        (vec!["--cut", "veh1@1"], "START_S+DURATION_S"),
        (vec!["--burst", "0.1"], "P_GB,P_BG"),
    ] {
        let out = temp_dir("channel-bad");
        let mut args = vec!["--llm", "rules"];
        args.extend(flags.iter().copied());
        let (code, _, stderr) = run_to_end(&args, &out)?;
        assert_eq!(code, 2, "{flags:?}: {stderr}");
        assert!(stderr.contains(why), "{flags:?}: {stderr}");
    }
    Ok(())
}
