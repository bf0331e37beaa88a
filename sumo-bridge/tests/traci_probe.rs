//! The TraCI client against the real SUMO (`$SUMO_HOME/bin/sumo`) on a tiny network:
//! a straight 3-lane road 0 → 700 → 1000 m along +x, lanes 3.6 m wide, centred on y = 0.
//! SUMO missing is a failure naming `scripts/setup`, never a skip.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use convoy_sumo_bridge::traci::constants::{sim_var, vehicle, vehicle_var};
use convoy_sumo_bridge::traci::{
    free_port, Client, Color, MoveToXY, SumoProcess, TraciError, Value,
};

const STEP: f64 = 0.025;
/// Lane centres (y, m) of the generated network, lane 0 (rightmost) first.
const LANE_Y: [f64; 3] = [-3.6, 0.0, 3.6];
const VARS: [u8; 3] = [
    vehicle_var::POSITION,
    vehicle_var::SPEED,
    vehicle_var::LANE_INDEX,
];

struct Fixture {
    sumo: PathBuf,
    dir: PathBuf,
    config: PathBuf,
}

impl Fixture {
    fn args(&self, seed: u32) -> Vec<String> {
        [
            "-c",
            &self.config.display().to_string(),
            "--step-length",
            &STEP.to_string(),
            "--seed",
            &seed.to_string(),
            "--no-step-log",
            "true",
            "-X",
            "never",
            "--collision.action",
            "none",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    }
}

fn sumo_home() -> PathBuf {
    if let Some(home) = std::env::var_os("SUMO_HOME").filter(|h| !h.is_empty()) {
        return PathBuf::from(home);
    }
    let out = Command::new("python3")
        .args(["-c", "import sumo; print(sumo.SUMO_HOME)"])
        .output();
    match out {
        Ok(o) if o.status.success() => PathBuf::from(String::from_utf8_lossy(&o.stdout).trim()),
        _ => panic!(
            "SUMO not found: SUMO_HOME is unset and `python3 -c 'import sumo'` failed; \
             run scripts/setup to install eclipse-sumo"
        ),
    }
}

fn run(cmd: &mut Command) {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("running {cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The network, routes and config, built once per test binary.
fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let home = sumo_home();
        let sumo = home.join("bin/sumo");
        let netconvert = home.join("bin/netconvert");
        for bin in [&sumo, &netconvert] {
            assert!(
                bin.is_file(),
                "{} does not exist: SUMO is not installed; run scripts/setup",
                bin.display()
            );
        }
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
            .join("traci_sumo")
            .join(std::process::id().to_string());
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let write = |name: &str, text: &str| std::fs::write(dir.join(name), text).unwrap();
        write(
            "road.nod.xml",
            r#"<nodes>
    <node id="n0" x="0" y="0"/>
    <node id="n1" x="700" y="0"/>
    <node id="n2" x="1000" y="0"/>
</nodes>
"#,
        );
        write(
            "road.edg.xml",
            r#"<edges>
    <edge id="e0" from="n0" to="n1" numLanes="3" speed="35" width="3.6" spreadType="center"/>
    <edge id="e1" from="n1" to="n2" numLanes="3" speed="35" width="3.6" spreadType="center"/>
</edges>
"#,
        );
        write(
            "road.rou.xml",
            r#"<routes>
    <route id="r0" edges="e0 e1"/>
    <vehicle id="v0" route="r0" depart="0" departLane="0" departPos="10" departSpeed="10"/>
    <vehicle id="v1" route="r0" depart="0" departLane="1" departPos="40" departSpeed="10"/>
</routes>
"#,
        );
        write(
            "road.sumocfg",
            r#"<configuration>
    <input>
        <net-file value="road.net.xml"/>
        <route-files value="road.rou.xml"/>
    </input>
</configuration>
"#,
        );
        run(Command::new(&netconvert)
            .current_dir(&dir)
            .args([
                "--node-files",
                "road.nod.xml",
                "--edge-files",
                "road.edg.xml",
            ])
            .args(["--output-file", "road.net.xml"])
            .args([
                "--offset.disable-normalization",
                "true",
                "--no-turnarounds",
                "true",
            ]));
        Fixture {
            sumo,
            config: dir.join("road.sumocfg"),
            dir,
        }
    })
}

/// SUMO on a fresh port, stderr in `<test>.log`, 10 s timeouts everywhere.
fn start(test: &str) -> (SumoProcess, Client) {
    start_with(test, &fixture().args(1))
}

fn start_with(test: &str, args: &[String]) -> (SumoProcess, Client) {
    let f = fixture();
    let port = free_port().unwrap();
    let log = f.dir.join(format!("{test}.log"));
    let (sumo, mut client) =
        SumoProcess::start(&f.sumo, args, port, &log, Duration::from_secs(20)).unwrap();
    client
        .set_timeouts(Duration::from_secs(10), Duration::from_secs(10))
        .unwrap();
    (sumo, client)
}

/// Step until `id` is in the network; returns the number of steps taken.
fn step_until_present(client: &mut Client, id: &str) -> usize {
    for n in 1..=100 {
        client.simulation_step().unwrap();
        if client.vehicle_ids().unwrap().iter().any(|v| v == id) {
            return n;
        }
    }
    panic!("{id} did not appear within 100 steps");
}

fn position(client: &mut Client, id: &str) -> (f64, f64) {
    client.vehicle_position(id).unwrap()
}

fn near(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-6
}

#[test]
fn probe_rate() {
    let (_sumo, mut client) = start("rate");
    step_until_present(&mut client, "v1");
    client.subscribe_vehicle("v0", &VARS).unwrap();
    client.subscribe_vehicle("v1", &VARS).unwrap();
    let t0 = Instant::now();
    for _ in 0..4000 {
        client.simulation_step().unwrap();
    }
    let a = t0.elapsed();
    let t0 = Instant::now();
    for i in 0..4000 {
        let x = 50.0 + f64::from(i) * 0.2;
        client
            .step_with(&[
                MoveToXY::new("v0", x, 0.0, 90.0),
                MoveToXY::new("v1", x + 20.0, 3.6, 90.0),
            ])
            .unwrap();
    }
    let b = t0.elapsed();
    eprintln!(
        "plain: {:?}/step, with 2 moves: {:?}/step",
        a / 4000,
        b / 4000
    );
}
