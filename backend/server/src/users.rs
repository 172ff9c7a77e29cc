//! Users, roles and tokens.
//!
//! Each user has a role (operator, supervisor, viewer) and one bearer token. The server's TOML
//! config stores only an argon2id hash of each token; `surgmoe users add` prints the token once.
//! A token reads `smt_<user>_<64 hex digits>`: the user's name in it picks the one hash to verify
//! (argon2 is slow on purpose, so the server does not try every user), and names are restricted
//! to `[a-z0-9-]` so the token splits unambiguously.
//!
//! The config is rewritten atomically (a temporary file renamed over it), so an interrupted
//! `users add` never leaves a half-written file.

use std::path::{Path, PathBuf};

use argon2::Argon2;
use argon2::password_hash::{PasswordHash, PasswordHasher as _, PasswordVerifier as _, SaltString};
use serde::{Deserialize, Serialize};
use surgmoe_shared::message::Role;

/// Why a users operation failed.
#[derive(Debug, thiserror::Error)]
pub enum UsersError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is not a valid surgmoe config: {reason}")]
    Invalid { path: PathBuf, reason: String },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("user name {name:?} must be 1 to 32 characters of a-z, 0-9 and -")]
    BadName { name: String },
    #[error("user {name:?} already exists; remove it first to issue a new token")]
    Exists { name: String },
    #[error("there is no user {name:?}")]
    NoSuchUser { name: String },
    #[error("unknown role {given:?}; expected operator, supervisor or viewer")]
    BadRole { given: String },
    #[error("cannot draw a random token from the operating system: {0}")]
    Random(String),
    #[error("cannot hash the token: {0}")]
    Hash(String),
}

/// One user as the config stores it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UserRecord {
    pub name: String,
    pub role: Role,
    /// argon2id PHC string of the token.
    pub token_hash: String,
    /// When the token stops working, Unix seconds; absent: never (configs written before
    /// tokens expired; `surgmoe users list` says so).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expires_at_s: Option<u64>,
}

impl UserRecord {
    /// A digest of the stored token hash: which token of the user a session was opened with.
    pub fn credential(&self) -> u64 {
        self.token_hash
            .bytes()
            .fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
                (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
            })
    }
}

/// How long a token issued by `surgmoe users add` works unless `--lifetime-days` says otherwise.
pub const DEFAULT_TOKEN_LIFETIME_DAYS: u64 = 90;

/// Why a token was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TokenRefusal {
    /// Not a token of any user (or not a token at all).
    Invalid,
    /// A user's token past its expiry.
    Expired,
}

/// Seconds since the Unix epoch, now.
pub fn unix_now_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

/// The server's config file. Unknown keys are refused, so a typo is an error, not a default.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServerConfig {
    /// What `surgmoe serve` runs; each key is a flag's name (`--data-dir` is `data_dir`), and a
    /// flag given on the command line overrides it.
    #[serde(default, skip_serializing_if = "ServeSettings::is_empty")]
    pub serve: ServeSettings,
    #[serde(default)]
    pub users: Vec<UserRecord>,
}

/// The `[serve]` table of the config file: the flags of `surgmoe serve`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServeSettings {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bind: Option<std::net::SocketAddr>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub static_dir: Option<PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_dir: Option<PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub models_dir: Option<PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tls_cert: Option<PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tls_key: Option<PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sim: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub condition: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub view_size: Option<String>,
    /// The phantom's display view for people, per eye, or `off`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub display_size: Option<String>,
    /// The phantom's display view's frames per second.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub display_fps: Option<u32>,
    /// Offer `/ws/stream` viewers H.264 beside JPEG (default: on, where an encoder is installed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stream_h264: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub secondary_port: Option<u16>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_right: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record_dir: Option<PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record_file_mb: Option<u64>,
    /// Record the display view beside the policy's input.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record_display: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub datasets: Option<Vec<PathBuf>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_tool_force_n: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tool_force_above_ceiling: Option<bool>,
    /// With `sim`: `phantom` or `ur5e` (the phantom filmed through the emulated UR5e path).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sim_rig: Option<String>,
    /// The phantom arm's safety force limit, N (the phantom only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sim_safety_force_n: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deadman: Option<surgmoe_shared::rest::DeadmanKind>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plain_http: Option<bool>,
    /// The servo and policy threads at real-time priority (default: on with the robot).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub realtime: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_stall_ms: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inference_stall_ms: Option<u64>,
}

impl ServeSettings {
    pub fn is_empty(&self) -> bool {
        *self == ServeSettings::default()
    }
}

impl ServerConfig {
    /// Reads `path`; a missing file is an empty config (the first `users add` creates it).
    pub fn load(path: &Path) -> Result<ServerConfig, UsersError> {
        let text = match std::fs::read_to_string(path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Ok(ServerConfig::default());
            }
            Err(source) => {
                return Err(UsersError::Read {
                    path: path.to_owned(),
                    source,
                });
            }
        };
        let config: ServerConfig = toml::from_str(&text).map_err(|e| UsersError::Invalid {
            path: path.to_owned(),
            reason: e.to_string(),
        })?;
        for user in &config.users {
            check_name(&user.name).map_err(|e| UsersError::Invalid {
                path: path.to_owned(),
                reason: e.to_string(),
            })?;
            PasswordHash::new(&user.token_hash).map_err(|e| UsersError::Invalid {
                path: path.to_owned(),
                reason: format!("user {}: token_hash is not a PHC hash: {e}", user.name),
            })?;
        }
        Ok(config)
    }

    /// Writes the config atomically.
    pub fn save(&self, path: &Path) -> Result<(), UsersError> {
        let text = toml::to_string_pretty(self).map_err(|e| UsersError::Invalid {
            path: path.to_owned(),
            reason: e.to_string(),
        })?;
        let tmp = path.with_extension("tmp");
        let write = |p: &Path, source| UsersError::Write {
            path: p.to_owned(),
            source,
        };
        std::fs::write(&tmp, text).map_err(|e| write(&tmp, e))?;
        std::fs::rename(&tmp, path).map_err(|e| write(path, e))
    }

    /// Adds a user whose token works for [`DEFAULT_TOKEN_LIFETIME_DAYS`] and returns it.
    pub fn add(&mut self, name: &str, role: Role) -> Result<String, UsersError> {
        self.add_for(name, role, DEFAULT_TOKEN_LIFETIME_DAYS)
    }

    /// Adds a user whose token works for `lifetime_days` and returns it (shown once; only the
    /// hash is kept).
    pub fn add_for(
        &mut self,
        name: &str,
        role: Role,
        lifetime_days: u64,
    ) -> Result<String, UsersError> {
        if lifetime_days == 0 {
            return Err(UsersError::Hash(
                "a token's lifetime must be at least one day".to_owned(),
            ));
        }
        check_name(name)?;
        if self.users.iter().any(|u| u.name == name) {
            return Err(UsersError::Exists {
                name: name.to_owned(),
            });
        }
        let mut secret = [0u8; 32];
        getrandom::fill(&mut secret).map_err(|e| UsersError::Random(e.to_string()))?;
        let token = format!(
            "smt_{name}_{}",
            secret
                .iter()
                .map(|b| format!("{b:02x}"))
                .collect::<String>()
        );
        let mut salt = [0u8; 16];
        getrandom::fill(&mut salt).map_err(|e| UsersError::Random(e.to_string()))?;
        let salt = SaltString::encode_b64(&salt).map_err(|e| UsersError::Hash(e.to_string()))?;
        let token_hash = Argon2::default()
            .hash_password(token.as_bytes(), &salt)
            .map_err(|e| UsersError::Hash(e.to_string()))?
            .to_string();
        self.users.push(UserRecord {
            name: name.to_owned(),
            role,
            token_hash,
            expires_at_s: Some(unix_now_s().saturating_add(lifetime_days.saturating_mul(86_400))),
        });
        Ok(token)
    }

    pub fn remove(&mut self, name: &str) -> Result<(), UsersError> {
        let before = self.users.len();
        self.users.retain(|u| u.name != name);
        if self.users.len() == before {
            return Err(UsersError::NoSuchUser {
                name: name.to_owned(),
            });
        }
        Ok(())
    }

    /// The user a token belongs to, if it is valid (argon2 verification: call it off the async
    /// runtime's workers). Every token costs one verification, whether its name part is a user
    /// or not, so the answer's time does not tell which names exist.
    pub fn verify(&self, token: &str) -> Option<&UserRecord> {
        self.verify_at(token, unix_now_s()).ok()
    }

    /// [`ServerConfig::verify`] at `now_s` (Unix seconds), saying why a token is refused: an
    /// expired token is told so only after its secret verified.
    pub fn verify_at(&self, token: &str, now_s: u64) -> Result<&UserRecord, TokenRefusal> {
        let user = token
            .strip_prefix("smt_")
            .and_then(|rest| rest.split_once('_'))
            .and_then(|(name, _)| self.users.iter().find(|u| u.name == name));
        let stored = user.map_or_else(|| dummy_hash().to_owned(), |u| u.token_hash.clone());
        let hash = PasswordHash::new(&stored).map_err(|_| TokenRefusal::Invalid)?;
        ARGON2_VERIFICATIONS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let verified = Argon2::default()
            .verify_password(token.as_bytes(), &hash)
            .is_ok();
        let user = user.filter(|_| verified).ok_or(TokenRefusal::Invalid)?;
        match user.expires_at_s {
            Some(expiry) if now_s >= expiry => Err(TokenRefusal::Expired),
            _ => Ok(user),
        }
    }
}

/// argon2 verifications done by this process (tests check that every token costs one).
pub static ARGON2_VERIFICATIONS: std::sync::atomic::AtomicU64 =
    std::sync::atomic::AtomicU64::new(0);

/// A hash with the same parameters as real tokens', of nothing anyone holds: tokens whose name
/// is no user are verified against it.
fn dummy_hash() -> &'static str {
    static DUMMY: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    DUMMY.get_or_init(|| {
        SaltString::encode_b64(b"surgmoe-no-user!")
            .ok()
            .and_then(|salt| {
                Argon2::default()
                    .hash_password(b"surgmoe: no such user", &salt)
                    .ok()
                    .map(|h| h.to_string())
            })
            .unwrap_or_default()
    })
}

fn check_name(name: &str) -> Result<(), UsersError> {
    let ok = (1..=32).contains(&name.len())
        && name
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(UsersError::BadName {
            name: name.to_owned(),
        })
    }
}

/// `operator`, `supervisor` or `viewer`.
pub fn parse_role(text: &str) -> Result<Role, UsersError> {
    match text {
        "operator" => Ok(Role::Operator),
        "supervisor" => Ok(Role::Supervisor),
        "viewer" => Ok(Role::Viewer),
        _ => Err(UsersError::BadRole {
            given: text.to_owned(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_token_expires_after_its_lifetime_and_is_told_so_only_with_its_secret() {
        let mut config = ServerConfig::default();
        let token = config.add_for("alice", Role::Operator, 2).unwrap();
        let expiry = config.users[0].expires_at_s.unwrap();
        let now = unix_now_s();
        assert!((expiry - now).abs_diff(2 * 86_400) < 60, "{expiry} {now}");
        assert!(config.verify_at(&token, expiry - 1).is_ok());
        assert_eq!(
            config.verify_at(&token, expiry).map(|u| u.name.clone()),
            Err(TokenRefusal::Expired)
        );
        // A wrong secret is invalid, expired or not: expiry says nothing without the secret.
        assert_eq!(
            config
                .verify_at("smt_alice_00", expiry + 10)
                .map(|u| u.name.clone()),
            Err(TokenRefusal::Invalid)
        );
        assert!(config.add_for("bob", Role::Viewer, 0).is_err());
        // A config from before expiry: its tokens do not expire.
        config.users[0].expires_at_s = None;
        assert!(config.verify_at(&token, u64::MAX).is_ok());
    }

    #[test]
    fn a_token_costs_one_verification_whether_or_not_its_name_is_a_user() {
        let mut config = ServerConfig::default();
        let token = config.add("alice", Role::Operator).unwrap();
        let count = || ARGON2_VERIFICATIONS.load(std::sync::atomic::Ordering::Relaxed);
        for bad in [
            "smt_alice_0000",   // a user's name, a wrong secret
            "smt_mallory_0000", // no such user
            "garbage",          // not even a token
        ] {
            let before = count();
            assert!(config.verify(bad).is_none(), "{bad}");
            assert!(
                count() > before,
                "{bad}: answered without an argon2 verification"
            );
        }
        assert_eq!(
            config.verify(&token).map(|u| u.name.as_str()),
            Some("alice")
        );
    }

    #[test]
    fn a_token_verifies_for_its_user_only_and_survives_a_round_trip_through_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("surgmoe.toml");
        let mut config = ServerConfig::load(&path).unwrap();
        assert!(config.users.is_empty(), "a missing file is an empty config");
        let alice = config.add("alice", Role::Operator).unwrap();
        let bob = config.add("bob", Role::Viewer).unwrap();
        config.save(&path).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(
            !text.contains(&alice) && text.contains("$argon2id$"),
            "only hashes are stored"
        );
        let loaded = ServerConfig::load(&path).unwrap();
        assert_eq!(loaded.verify(&alice).map(|u| u.role), Some(Role::Operator));
        assert_eq!(loaded.verify(&bob).map(|u| u.role), Some(Role::Viewer));
        // Alice's secret under Bob's name, a changed digit, garbage: refused.
        let forged = alice.replace("smt_alice_", "smt_bob_");
        assert!(loaded.verify(&forged).is_none());
        let mut changed = alice.clone();
        let last = changed.pop().unwrap();
        changed.push(if last == '0' { '1' } else { '0' });
        assert!(loaded.verify(&changed).is_none());
        for bad in ["", "smt_", "smt_alice", "Bearer x", "smt_carol_00"] {
            assert!(loaded.verify(bad).is_none(), "{bad:?}");
        }
    }

    #[test]
    fn bad_names_duplicates_and_bad_files_are_errors() {
        let mut config = ServerConfig::default();
        for name in ["", "Alice", "a_b", "x".repeat(33).as_str()] {
            assert!(matches!(
                config.add(name, Role::Viewer),
                Err(UsersError::BadName { .. })
            ));
        }
        config.add("ann", Role::Viewer).unwrap();
        assert!(matches!(
            config.add("ann", Role::Operator),
            Err(UsersError::Exists { .. })
        ));
        assert!(matches!(
            config.remove("zed"),
            Err(UsersError::NoSuchUser { .. })
        ));
        config.remove("ann").unwrap();
        assert!(config.users.is_empty());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        for text in [
            "users = 3",
            "[[users]]\nname = \"a\"\nrole = \"pilot\"\ntoken_hash = \"x\"",
            "[[users]]\nname = \"a\"\nrole = \"viewer\"\ntoken_hash = \"not a hash\"",
            "colour = \"blue\"",
        ] {
            std::fs::write(&path, text).unwrap();
            assert!(
                matches!(ServerConfig::load(&path), Err(UsersError::Invalid { .. })),
                "{text}"
            );
        }
        assert!(matches!(
            parse_role("pilot"),
            Err(UsersError::BadRole { .. })
        ));
    }
}

#[cfg(test)]
mod serve_settings_tests {
    use super::*;

    #[test]
    fn the_serve_table_survives_users_add_and_refuses_unknown_keys() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("surgmoe.toml");
        std::fs::write(
            &path,
            "[serve]\nsim = true\npolicy = \"expert\"\nseed = 4\ndata_dir = \"/var/lib/surgmoe\"\n",
        )
        .unwrap();
        let mut config = ServerConfig::load(&path).unwrap();
        assert_eq!(config.serve.sim, Some(true));
        assert_eq!(config.serve.seed, Some(4));
        config.add("olivia", Role::Operator).unwrap();
        config.save(&path).unwrap();
        let again = ServerConfig::load(&path).unwrap();
        assert_eq!(again.serve, config.serve);
        assert_eq!(again.users.len(), 1);
        std::fs::write(&path, "[serve]\nsimm = true\n").unwrap();
        let error = ServerConfig::load(&path).unwrap_err();
        assert!(error.to_string().contains("simm"), "{error}");
    }
}
