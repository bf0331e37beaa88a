//! Signed beacons (`--sign-beacons`): as V2X security (IEEE 1609.2) signs every
//! broadcast, each beacon carries its vehicle's Ed25519 signature and every receiver
//! checks it against the sender's public key, so that a process that may put on a
//! vehicle's V2V key without holding its signing key (one with that vehicle's TLS
//! certificate, or the router's) still cannot forge what the vehicle says. Each agent
//! holds its own signing key only (a local run's share of the certificate folder, a
//! fleet replica's enrolment answer).
//!
//! The run's coordinator makes one key pair per vehicle into the run's certificate
//! folder: `NAME.sign` (the private key, PKCS#8, owner-only) and `signers.json` (every
//! vehicle's public key, hex). A signed payload is the message's bytes followed by the
//! 64 bytes of the signature over them.

use convoy_proto::VehicleId;
use ring::rand::SystemRandom;
use ring::signature::{Ed25519KeyPair, KeyPair, UnparsedPublicKey, ED25519};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The public keys' file in a run's certificate folder.
pub const SIGNERS_FILE: &str = "signers.json";
/// The length of an Ed25519 signature.
pub const SIGNATURE_LEN: usize = 64;

/// Why signing keys could not be made or read.
#[derive(Debug, thiserror::Error)]
pub enum SignError {
    #[error("cannot make a signing key")]
    Generate,
    #[error("{}: {reason}", path.display())]
    File { path: PathBuf, reason: String },
}

/// A key file's path for `name` in `dir`.
pub fn key_file(dir: &Path, name: &VehicleId) -> PathBuf {
    dir.join(format!("{name}.sign"))
}

/// Makes a key pair per vehicle into `dir`: `NAME.sign` (owner-only) and
/// [`SIGNERS_FILE`] with every public key.
pub fn generate(dir: &Path, vehicles: &[VehicleId]) -> Result<(), SignError> {
    let rng = SystemRandom::new();
    let mut public = BTreeMap::new();
    for v in vehicles {
        let pkcs8 = Ed25519KeyPair::generate_pkcs8(&rng).map_err(|_| SignError::Generate)?;
        let pair = Ed25519KeyPair::from_pkcs8(pkcs8.as_ref()).map_err(|_| SignError::Generate)?;
        public.insert(v.to_string(), hex(pair.public_key().as_ref()));
        let path = key_file(dir, v);
        crate::pki::write_private(&path, pkcs8.as_ref()).map_err(|e| SignError::File {
            path,
            reason: e.to_string(),
        })?;
    }
    let path = dir.join(SIGNERS_FILE);
    let text = serde_json::to_string(&public).unwrap_or_default();
    crate::pki::write_private(&path, text.as_bytes()).map_err(|e| SignError::File {
        path,
        reason: e.to_string(),
    })
}

/// One vehicle's signing key and every vehicle's public key: what an agent signs with
/// and checks with.
#[derive(Clone)]
pub struct Signing {
    key: Arc<Ed25519KeyPair>,
    public: Arc<BTreeMap<VehicleId, UnparsedPublicKey<Vec<u8>>>>,
}

impl std::fmt::Debug for Signing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Signing")
            .field("signers", &self.public.len())
            .finish_non_exhaustive()
    }
}

impl Signing {
    /// `me`'s key and the run's public keys from the certificate folder `dir`.
    pub fn load(dir: &Path, me: &VehicleId) -> Result<Self, SignError> {
        let path = key_file(dir, me);
        let pkcs8 = std::fs::read(&path).map_err(|e| SignError::File {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        Self::with_key(&pkcs8, &path, dir)
    }

    /// The key `pkcs8` (from `origin`, for errors: a file, an enrolment) and the run's
    /// public keys from the certificate folder `dir`.
    pub fn with_key(pkcs8: &[u8], origin: &Path, dir: &Path) -> Result<Self, SignError> {
        let err = |path: &Path, reason: String| SignError::File {
            path: path.to_path_buf(),
            reason,
        };
        let key = Ed25519KeyPair::from_pkcs8(pkcs8)
            .map_err(|e| err(origin, format!("not an Ed25519 key: {e}")))?;
        let path = dir.join(SIGNERS_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| err(&path, e.to_string()))?;
        let listed: BTreeMap<String, String> =
            serde_json::from_str(&text).map_err(|e| err(&path, e.to_string()))?;
        let mut public = BTreeMap::new();
        for (name, key_hex) in listed {
            let id: VehicleId = name
                .parse()
                .map_err(|_| err(&path, format!("{name:?} is not a vehicle id")))?;
            let bytes = unhex(&key_hex)
                .filter(|b| b.len() == 32)
                .ok_or_else(|| err(&path, format!("{name}: not a 32-byte hex key")))?;
            public.insert(id, UnparsedPublicKey::new(&ED25519, bytes));
        }
        Ok(Self {
            key: Arc::new(key),
            public: Arc::new(public),
        })
    }

    /// `payload` followed by this vehicle's signature over it.
    pub fn seal(&self, mut payload: Vec<u8>) -> Vec<u8> {
        let signature = self.key.sign(&payload);
        payload.extend_from_slice(signature.as_ref());
        payload
    }

    /// The message of a payload `sender` signed, or why it is refused.
    pub fn open<'a>(&self, sender: &VehicleId, payload: &'a [u8]) -> Result<&'a [u8], String> {
        let Some(cut) = payload.len().checked_sub(SIGNATURE_LEN) else {
            return Err("unsigned beacon".to_owned());
        };
        let (message, signature) = payload.split_at(cut);
        let key = self
            .public
            .get(sender)
            .ok_or_else(|| format!("beacon from {sender}, who has no signing key"))?;
        key.verify(message, signature)
            .map_err(|_| format!("beacon with a bad signature for {sender}"))?;
        Ok(message)
    }
}

/// Bytes as lower-case hex (a signing key in an enrolment answer, a public key).
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Hex back to bytes; `None` unless every character is a hex digit and they pair up.
pub fn unhex(s: &str) -> Option<Vec<u8>> {
    let digits: Option<Vec<u8>> = s
        .chars()
        .map(|c| c.to_digit(16).and_then(|d| u8::try_from(d).ok()))
        .collect();
    let digits = digits?;
    if !digits.len().is_multiple_of(2) {
        return None;
    }
    Some(digits.chunks(2).map(|p| p[0] << 4 | p[1]).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_beacon_opens_only_with_its_senders_key_and_unchanged() {
        let dir = crate::pki::run_dir("sign-unit");
        let ca = crate::pki::RunCa::create(&dir, "sign-unit").unwrap_or_else(|e| panic!("{e}"));
        let (v1, v2) = (VehicleId::cav(1), VehicleId::cav(2));
        generate(ca.dir(), &[v1.clone(), v2.clone()]).unwrap_or_else(|e| panic!("{e}"));
        let one = Signing::load(ca.dir(), &v1).unwrap_or_else(|e| panic!("{e}"));
        let two = Signing::load(ca.dir(), &v2).unwrap_or_else(|e| panic!("{e}"));
        let sealed = one.seal(b"beacon".to_vec());
        assert_eq!(two.open(&v1, &sealed), Ok(&b"beacon"[..]));
        // veh2 signing a beacon it puts on veh1's key: refused.
        let forged = two.seal(b"beacon".to_vec());
        assert!(one.open(&v1, &forged).is_err());
        // One bit changed, a signature cut off, an unknown sender: refused.
        let mut flipped = sealed.clone();
        flipped[0] ^= 1;
        assert!(two.open(&v1, &flipped).is_err());
        assert!(two.open(&v1, &sealed[..10]).is_err());
        assert!(two.open(&VehicleId::cav(9), &sealed).is_err());
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(key_file(ca.dir(), &v1))
            .map(|m| m.permissions().mode() & 0o777)
            .unwrap_or(0);
        assert_eq!(mode, 0o600);
    }
}
