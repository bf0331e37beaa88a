//! A secure fleet's certificates (`convoy fleet up`): the run's CA, made here, and one
//! share per service in a private folder on the host, each bind-mounted read-only at
//! `/tls` into its service's containers and holding only what that service needs:
//!
//! | share | certificates (with `ca.pem` and `acl.json`) |
//! |---|---|
//! | `router` | `router` (its names: `router`, its container's, the published address) |
//! | `bridge` | `bridge`, and every CAV's (and signing key, `--sign-beacons`), which it hands to the replica that claims it |
//! | `memory`, `coordinator` | their own |
//! | `agent` | `enrol`: it may only claim a vehicle ([`convoy_node::acl::ENROL`]) |
//! | `observer` | `observer`: this command's own session on the published port |
//! | `edge` (`--only core`) | `router`, `enrol`, `observer`: the other side of a split fleet |
//!
//! The replicas are identical, so none carries a vehicle's certificate: each starts
//! with the enrolment certificate, claims an id, receives that vehicle's certificate
//! and key in the answer (through the router, over TLS) and reconnects as the vehicle,
//! holding them in memory only. The router enforces the run's access control on every
//! client (every process is its client), and the clients enforce it too.
//!
//! Files are their owner's only (0700 folders, 0600 files). The containers of the
//! router, bridge, memory and agents run as uid 10001 when this command runs as root
//! (their shares are handed to that uid), else as the invoking user; the coordinator's
//! always as the invoking user (it writes the results). Everything is removed with the
//! fleet's working folder when this command ends.

use super::Part;
use anyhow::{Context, Result};
use convoy_node::acl::{ENROL, OBSERVER};
use convoy_node::pki::{self, RunCa};
use convoy_proto::{RunId, VehicleId};
use std::os::unix::fs::DirBuilderExt;
use std::path::{Path, PathBuf};

/// The uid (and gid) the fleet's images run as.
const SERVICE_UID: u32 = 10001;

/// The shares every service's mount needs (empty for a service the part does not run).
const SHARES: [&str; 6] = [
    "router",
    "bridge",
    "memory",
    "coordinator",
    "agent",
    "observer",
];

/// A secure fleet's certificates on the host.
pub struct FleetTls {
    root: PathBuf,
    /// The user the services' containers run as (`uid:gid`).
    pub service_user: String,
    // The CA lives as long as the fleet (its folder, with every key, goes with it).
    _ca: Option<RunCa>,
}

impl FleetTls {
    /// Makes the run's CA under `root` (a new folder) and every share of `part`: for the
    /// whole fleet or its core, the CA issues every certificate; for `--only agents`,
    /// the shares come from the core's `edge` share (`edge`).
    pub fn make(
        root: &Path,
        run: &RunId,
        cavs: &[VehicleId],
        router_names: &[String],
        part: Part,
        edge: Option<&Path>,
        sign_beacons: bool,
    ) -> Result<Self> {
        std::fs::DirBuilder::new()
            .mode(0o700)
            .create(root)
            .with_context(|| format!("cannot create {}", root.display()))?;
        let ca = match (part, edge) {
            (Part::Agents, Some(edge)) => {
                for (share, names) in [
                    ("router", &["router"][..]),
                    ("agent", &[ENROL][..]),
                    ("observer", &[OBSERVER][..]),
                ] {
                    pki::share(edge, names, &root.join(share)).with_context(|| {
                        format!("--certs {}: not the core's edge share", edge.display())
                    })?;
                }
                None
            }
            (Part::Agents, None) => anyhow::bail!(
                "--only agents of a secure fleet needs the core's certificates: --certs DIR (the folder `convoy fleet up --only core` printed), or --insecure on both sides"
            ),
            _ => {
                let ca = RunCa::create(&root.join("issued"), run.as_str())?;
                ca.issue_for("router", router_names)?;
                for name in ["bridge", "memory", "coordinator", ENROL, OBSERVER] {
                    ca.issue(name)?;
                }
                for v in cavs {
                    ca.issue(v.as_str())?;
                }
                ca.write_policy(&convoy_node::acl::policy(run, cavs))?;
                if sign_beacons {
                    // Every share gets the public keys; the bridge's the private ones,
                    // which go to each replica with its certificate.
                    convoy_node::sign::generate(ca.dir(), cavs)?;
                }
                let vehicles: Vec<&str> = cavs.iter().map(VehicleId::as_str).collect();
                let bridge: Vec<&str> = std::iter::once("bridge").chain(vehicles).collect();
                for (share, names) in [
                    ("router", vec!["router"]),
                    ("bridge", bridge),
                    ("memory", vec!["memory"]),
                    ("coordinator", vec!["coordinator"]),
                    ("agent", vec![ENROL]),
                    ("observer", vec![OBSERVER]),
                ] {
                    ca.export(&names, &root.join(share))?;
                }
                if part == Part::Core {
                    ca.export(&["router", ENROL, OBSERVER], &root.join("edge"))?;
                }
                Some(ca)
            }
        };
        // Every service mounts a share: the ones this part does not run get an empty one.
        for share in SHARES {
            let dir = root.join(share);
            if !dir.exists() {
                std::fs::DirBuilder::new()
                    .mode(0o700)
                    .create(&dir)
                    .with_context(|| format!("cannot create {}", dir.display()))?;
            }
        }
        let root_user = nix::unistd::getuid().is_root();
        let service_user = if root_user {
            // Root hands the services' shares to the images' own user.
            for share in ["router", "bridge", "memory", "agent"] {
                chown_tree(&root.join(share), SERVICE_UID)?;
            }
            format!("{SERVICE_UID}:{SERVICE_UID}")
        } else {
            super::user()
        };
        Ok(Self {
            root: root.to_path_buf(),
            service_user,
            _ca: ca,
        })
    }

    /// The folder of the fleet's shares (`bus.json`'s `tls_dir`).
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// A service's share (`router`, `bridge`, `memory`, `coordinator`, `agent`,
    /// `observer`, `edge`); one of a service this part does not run is empty.
    pub fn share(&self, name: &str) -> PathBuf {
        self.root.join(name)
    }
}

/// Hands a share (the folder and its files) to `uid`.
fn chown_tree(dir: &Path, uid: u32) -> Result<()> {
    let own = |p: &Path| {
        std::os::unix::fs::chown(p, Some(uid), Some(uid))
            .with_context(|| format!("cannot hand {} to uid {uid}", p.display()))
    };
    own(dir)?;
    for entry in std::fs::read_dir(dir)? {
        own(&entry?.path())?;
    }
    Ok(())
}
