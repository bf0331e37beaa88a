//! Identity on the bus: a private certificate authority per run and one certificate per
//! process, for Zenoh's own mutual TLS (every link, both ends authenticated).
//!
//! The CA's key is made in the coordinator and never leaves its memory: once the run's
//! coordinator is gone nothing more can be signed for the run. A listener admits only
//! certificates of its run's CA (`ca.pem`), so a certificate of one run opens no link
//! of another; a connecting process trusts `ca.pem` on top of the public roots Zenoh
//! loads (zenoh-link-tls), which issue nothing for the loopback names a local run
//! dials. Certificates keep rcgen's default validity (no expiry to speak of): the run's
//! CA dies with the run, and nothing but the run trusts it. A
//! process's certificate names it in its common name — the vehicle id (`veh3`), or
//! `bridge`, `coordinator`, `memory`, `router` — which is what Zenoh's access control
//! matches (`cert_common_names`, [`crate::acl`]). Its names for the TLS handshake are `localhost` and
//! 127.0.0.1 (a local run listens on loopback only), and it may serve and connect, as
//! every peer of a mesh does both.
//!
//! The folder holding the files is made for the run, readable by its owner only, as is
//! every key file in it; it is removed when the run's [`RunCa`] is dropped. It is never
//! under a results folder.

use rcgen::{
    BasicConstraints, Certificate, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa,
    KeyPair, KeyUsagePurpose, SanType,
};
use std::io::Write;
use std::net::{IpAddr, Ipv4Addr};
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

/// The run CA's certificate in a certificate folder.
pub const CA_FILE: &str = "ca.pem";

/// Why a run's certificates could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PkiError {
    #[error("cannot make the run's certificates: {0}")]
    Cert(#[from] rcgen::Error),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("invalid certificate name {0:?}: use 1 to 32 characters from A-Z a-z 0-9 _ -")]
    Name(String),
}

pub type Result<T> = std::result::Result<T, PkiError>;

/// One process's files for Zenoh's TLS: the CA it trusts, its certificate, its key,
/// and the run's access control if its folder has one ([`crate::acl`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    pub ca: PathBuf,
    pub cert: Pem,
    pub key: Pem,
    pub acl: Option<PathBuf>,
}

/// A certificate or a private key: a file, or PEM text held in memory only (what an
/// enrolled fleet replica was handed; never written anywhere). `Debug` shows no text.
#[derive(Clone, PartialEq, Eq)]
pub enum Pem {
    File(PathBuf),
    Text(String),
}

impl std::fmt::Debug for Pem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Pem::File(p) => write!(f, "{}", p.display()),
            Pem::Text(_) => f.write_str("<in memory>"),
        }
    }
}

impl Pem {
    /// The file, if it is one.
    pub fn file(&self) -> Option<&Path> {
        match self {
            Pem::File(p) => Some(p),
            Pem::Text(_) => None,
        }
    }
}

impl Identity {
    /// `name`'s files in the certificate folder `dir`: `ca.pem`, `NAME.pem`, `NAME.key`.
    pub fn in_dir(dir: &Path, name: &str) -> Result<Self> {
        check_name(name)?;
        Ok(Self {
            ca: dir.join(CA_FILE),
            cert: Pem::File(dir.join(format!("{name}.pem"))),
            key: Pem::File(dir.join(format!("{name}.key"))),
            acl: Some(dir.join(crate::acl::FILE)).filter(|f| f.exists()),
        })
    }

    /// The identity an enrolled replica was handed (`credentials`, held in memory), with
    /// the CA and the access control of the folder `dir` it enrolled from.
    pub fn enrolled(dir: &Path, credentials: &convoy_proto::Credentials) -> Self {
        Self {
            ca: dir.join(CA_FILE),
            cert: Pem::Text(credentials.cert_pem.clone()),
            key: Pem::Text(credentials.key_pem.clone()),
            acl: Some(dir.join(crate::acl::FILE)).filter(|f| f.exists()),
        }
    }
}

/// Names become file names and common names: the id alphabet only (as a vehicle id).
fn check_name(name: &str) -> Result<()> {
    match name.parse::<convoy_proto::VehicleId>() {
        Ok(_) => Ok(()),
        Err(_) => Err(PkiError::Name(name.chars().take(64).collect())),
    }
}

/// A run's certificate authority and the folder of the certificates it issued.
pub struct RunCa {
    dir: PathBuf,
    cert: Certificate,
    key: KeyPair,
}

impl std::fmt::Debug for RunCa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunCa")
            .field("dir", &self.dir)
            .finish_non_exhaustive()
    }
}

impl RunCa {
    /// Makes the run's CA and its folder `dir`, which must not exist yet (mode 0700; a
    /// folder someone else made first is refused, not used).
    pub fn create(dir: &Path, run: &str) -> Result<Self> {
        let io = |source| PkiError::Io {
            path: dir.to_path_buf(),
            source,
        };
        std::fs::DirBuilder::new()
            .mode(0o700)
            .create(dir)
            .map_err(io)?;
        // Nothing of a CA that could not be made stays behind.
        Self::make(dir, run).inspect_err(|_| {
            let _ = std::fs::remove_dir_all(dir);
        })
    }

    fn make(dir: &Path, run: &str) -> Result<Self> {
        let key = KeyPair::generate()?;
        let mut params = CertificateParams::new(Vec::<String>::new())?;
        params.distinguished_name = rcgen::DistinguishedName::new();
        params
            .distinguished_name
            .push(DnType::CommonName, format!("convoy run {run} CA"));
        params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
        params.key_usages = vec![
            KeyUsagePurpose::KeyCertSign,
            KeyUsagePurpose::CrlSign,
            KeyUsagePurpose::DigitalSignature,
        ];
        let cert = params.self_signed(&key)?;
        let ca = Self {
            dir: dir.to_path_buf(),
            cert,
            key,
        };
        write_private(&dir.join(CA_FILE), ca.cert.pem().as_bytes())?;
        Ok(ca)
    }

    /// The certificate folder (`--tls-dir` of the run's processes).
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Issues `name`'s certificate and key into the folder.
    pub fn issue(&self, name: &str) -> Result<Identity> {
        self.issue_for(name, &[])
    }

    /// Issues `name`'s certificate and key into the folder, valid for the TLS names
    /// `localhost`, 127.0.0.1 and `names` (host names or addresses others dial to reach
    /// this process: a fleet router's service and container names).
    pub fn issue_for(&self, name: &str, names: &[String]) -> Result<Identity> {
        let id = Identity::in_dir(&self.dir, name)?;
        let key = KeyPair::generate()?;
        let mut params = CertificateParams::new(vec!["localhost".to_owned()])?;
        params
            .subject_alt_names
            .push(SanType::IpAddress(IpAddr::V4(Ipv4Addr::LOCALHOST)));
        for n in names {
            let san = match n.parse::<IpAddr>() {
                Ok(ip) => SanType::IpAddress(ip),
                Err(_) => SanType::DnsName(n.as_str().try_into()?),
            };
            if !params.subject_alt_names.contains(&san) {
                params.subject_alt_names.push(san);
            }
        }
        params.distinguished_name = rcgen::DistinguishedName::new();
        params.distinguished_name.push(DnType::CommonName, name);
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        params.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        params.use_authority_key_identifier_extension = true;
        let cert = params.signed_by(&key, &self.cert, &self.key)?;
        write_private(
            &self.dir.join(format!("{name}.key")),
            key.serialize_pem().as_bytes(),
        )?;
        write_private(&self.dir.join(format!("{name}.pem")), cert.pem().as_bytes())?;
        Ok(id)
    }

    /// Copies the CA's certificate, the access control (if written) and the files of
    /// `names` into a new folder `to` (mode 0700, every file 0600): one process's share
    /// of the run's certificates, without the others' keys.
    pub fn export(&self, names: &[&str], to: &Path) -> Result<()> {
        share(&self.dir, names, to)
    }
}

/// Copies the public files of the certificate folder `from` (`ca.pem`, and `acl.json`
/// and `signers.json` if there) and the files of `names` (`NAME.pem`, `NAME.key`, and
/// `NAME.sign` if there) into a new folder `to` (mode 0700, every file 0600).
pub fn share(from: &Path, names: &[&str], to: &Path) -> Result<()> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| PkiError::Io { path, source }
    };
    for n in names {
        check_name(n)?;
    }
    std::fs::DirBuilder::new()
        .mode(0o700)
        .create(to)
        .map_err(io(to))?;
    let mut files = vec![CA_FILE.to_owned()];
    for public in [crate::acl::FILE, crate::sign::SIGNERS_FILE] {
        if from.join(public).exists() {
            files.push(public.to_owned());
        }
    }
    for n in names {
        files.extend([format!("{n}.pem"), format!("{n}.key")]);
        let sign = format!("{n}.sign");
        if from.join(&sign).exists() {
            files.push(sign);
        }
    }
    for f in files {
        let from = from.join(&f);
        let bytes = std::fs::read(&from).map_err(io(&from))?;
        write_private(&to.join(&f), &bytes)?;
    }
    Ok(())
}

impl RunCa {
    /// Writes the run's access control ([`crate::acl::policy`]) into the folder: every
    /// process that takes its identity from the folder afterwards enforces it.
    pub fn write_policy(&self, policy: &serde_json::Value) -> Result<()> {
        write_private(
            &self.dir.join(crate::acl::FILE),
            policy.to_string().as_bytes(),
        )
    }
}

impl Drop for RunCa {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Writes a new file readable and writable by its owner only.
pub(crate) fn write_private(path: &Path, bytes: &[u8]) -> Result<()> {
    let io = |source| PkiError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(path)
        .map_err(io)?;
    file.write_all(bytes).map_err(io)?;
    file.sync_all().map_err(io)
}

/// A fresh certificate folder path for run `run` under the system's temporary folder
/// (the process id keeps two coordinators of one run id apart).
pub fn run_dir(run: &str) -> PathBuf {
    std::env::temp_dir().join(format!("convoy-tls-{run}-{}", std::process::id()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn the_folder_and_every_file_are_the_owners_only_and_go_with_the_ca() {
        let dir = run_dir("pki-unit");
        let ca = RunCa::create(&dir, "pki-unit").unwrap();
        let id = ca.issue("veh3").unwrap();
        assert_eq!(id, Identity::in_dir(&dir, "veh3").unwrap());
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&dir), 0o700);
        let (cert, key) = (id.cert.file().unwrap(), id.key.file().unwrap());
        for f in [id.ca.as_path(), cert, key] {
            assert_eq!(mode(f), 0o600, "{}", f.display());
        }
        let key = std::fs::read_to_string(key).unwrap();
        assert!(key.starts_with("-----BEGIN PRIVATE KEY-----"));
        assert!(std::fs::read_to_string(cert)
            .unwrap()
            .starts_with("-----BEGIN CERTIFICATE-----"));
        // The CA's key is never written.
        let files: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().collect();
        assert_eq!(files.len(), 3);
        // Issued twice is refused, not overwritten.
        assert!(ca.issue("veh3").is_err());
        // A folder that exists already is refused.
        assert!(RunCa::create(&dir, "pki-unit").is_err());
        drop(ca);
        assert!(!dir.exists());
    }

    #[test]
    fn a_share_holds_the_ca_and_its_own_files_only() {
        let dir = run_dir("pki-share");
        let ca = RunCa::create(&dir, "pki-share").unwrap();
        ca.issue_for("router", &["router".to_owned(), "10.1.2.3".to_owned()])
            .unwrap();
        ca.issue("veh1").unwrap();
        ca.write_policy(&serde_json::json!({"enabled": true}))
            .unwrap();
        let share = dir.with_extension("share");
        ca.export(&["router"], &share).unwrap();
        let mut names: Vec<String> = std::fs::read_dir(&share)
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names, ["acl.json", "ca.pem", "router.key", "router.pem"]);
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&share), 0o700);
        assert_eq!(mode(&share.join("router.key")), 0o600);
        // A share is made once; a name outside the alphabet is refused.
        assert!(ca.export(&["router"], &share).is_err());
        assert!(ca.export(&["../veh1"], &dir.with_extension("bad")).is_err());
        assert!(!dir.with_extension("bad").exists());
        std::fs::remove_dir_all(&share).unwrap();
    }

    #[test]
    fn names_outside_the_id_alphabet_are_refused() {
        for bad in ["", "../ca", "veh 1", "a/b", &"x".repeat(33)] {
            assert!(matches!(
                Identity::in_dir(Path::new("/x"), bad),
                Err(PkiError::Name(_))
            ));
        }
    }
}
