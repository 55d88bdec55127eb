//! `saferl certs`: the credentials and zenoh configs of a secured cluster.
//!
//! One certificate authority, and per identity (the router, each role, each
//! actor by id) a certificate whose common name is the identity, a random
//! password, and the zenoh configs it joins with. zenoh enforces the rest:
//! TLS with client certificates (mTLS), user/password authentication
//! against the router's dictionary, and an access-control list by identity
//! (`access_control`): only learners put weights and control, actor i only
//! its own keys, only planners answer `plan`, the recorder only reads.
//!
//! The files in `broker-config/` named `tls-*.json5` are this module's
//! output for `--out certs --actors 2` (a test checks it), with the
//! identity's password left for `saferl certs` to fill in.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};
use serde_json::{json, Value};

/// The roles that are not actors, each one identity.
pub const ROLE_IDENTITIES: [&str; 5] = [
    "learner",
    "reward-learner",
    "planner",
    "evaluator",
    "recorder",
];

/// What `saferl certs` makes.
#[derive(Clone, Debug)]
pub struct CertsOptions {
    /// Folder to write into; the configs name their files under it as given.
    pub out: PathBuf,
    /// Actors 0..actors, one identity each.
    pub actors: u32,
    /// Host names or IP addresses the certificates are valid for, besides
    /// localhost and 127.0.0.1 (the router's and any listening peer's).
    pub hosts: Vec<String>,
    /// The router's endpoint, as the clients connect to it (`tls/HOST:PORT`).
    pub router: String,
    /// Days the certificates are valid.
    pub days: u32,
    /// Replace an existing authority (every certificate it signed stops working).
    pub force: bool,
}

pub fn identities(actors: u32) -> Vec<String> {
    ROLE_IDENTITIES
        .iter()
        .map(|r| r.to_string())
        .chain((0..actors).map(|i| format!("actor-{i}")))
        .collect()
}

pub fn certs(opts: &CertsOptions) -> Result<()> {
    let port = router_port(&opts.router)?;
    if opts.actors == 0 || opts.actors > 4096 {
        bail!("--actors {}: allowed values are 1 to 4096", opts.actors);
    }
    if opts.days == 0 || opts.days > 3650 {
        bail!("--days {}: allowed values are 1 to 3650", opts.days);
    }
    let dir = &opts.out;
    if dir.join("ca.key").exists() && !opts.force {
        bail!(
            "{} already holds a certificate authority (ca.key); pass --force to replace it \
             (every certificate it signed stops working)",
            dir.display()
        );
    }
    std::fs::create_dir_all(dir).with_context(|| format!("create {}", dir.display()))?;

    let now = time::OffsetDateTime::now_utc();
    let not_before = now - time::Duration::days(1);
    let not_after = now + time::Duration::days(opts.days as i64);

    let ca_key = KeyPair::generate()?;
    let mut ca = CertificateParams::new(Vec::new())?;
    ca.distinguished_name
        .push(DnType::CommonName, "saferl cluster CA");
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    ca.not_before = not_before;
    ca.not_after = not_after;
    let ca_cert = ca.self_signed(&ca_key)?;
    write_secret(&dir.join("ca.key"), &ca_key.serialize_pem())?;
    write_file(&dir.join("ca.pem"), &ca_cert.pem())?;
    let issuer = Issuer::new(ca, ca_key);

    let mut sans = vec!["localhost".to_string(), "127.0.0.1".to_string()];
    for h in &opts.hosts {
        if !sans.contains(h) {
            sans.push(h.clone());
        }
    }
    let mut dictionary = String::new();
    let names: Vec<String> = std::iter::once("router".to_string())
        .chain(identities(opts.actors))
        .collect();
    for name in &names {
        let key = KeyPair::generate()?;
        let mut params = CertificateParams::new(sans.clone())
            .map_err(|e| anyhow!("--host: {e} (a host name or an IP address)"))?;
        params.distinguished_name.push(DnType::CommonName, name);
        params.key_usages = vec![
            KeyUsagePurpose::DigitalSignature,
            KeyUsagePurpose::KeyEncipherment,
        ];
        // Every identity may listen (a peer, a second router) and connect.
        params.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        params.not_before = not_before;
        params.not_after = not_after;
        let cert = params.signed_by(&key, &issuer)?;
        write_secret(&dir.join(format!("{name}.key")), &key.serialize_pem())?;
        write_file(&dir.join(format!("{name}.pem")), &cert.pem())?;
        if name == "router" {
            continue;
        }
        let password = random_password()?;
        dictionary.push_str(&format!("{name}:{password}\n"));
        write_secret(
            &dir.join(format!("{name}.json5")),
            &client_config_text(dir, name, &opts.router, &password),
        )?;
        write_secret(
            &dir.join(format!("{name}-peer.json5")),
            &peer_config_text(dir, name, &password, opts.actors),
        )?;
    }
    write_secret(&dir.join("passwords.txt"), &dictionary)?;
    write_file(
        &dir.join("router.json5"),
        &router_config_text(dir, port, opts.actors),
    )?;
    say!(
        "{}: a CA, {} identities (router, {}, actor-0..{}), their passwords (passwords.txt, \
         the router's dictionary) and zenoh configs (<identity>.json5 as a client of {}, \
         <identity>-peer.json5 as a peer, router.json5)",
        dir.display(),
        names.len(),
        ROLE_IDENTITIES.join(", "),
        opts.actors - 1,
        opts.router
    );
    Ok(())
}

/// The port of `tls/HOST:PORT`: the router listens on it on every interface.
fn router_port(endpoint: &str) -> Result<u16> {
    let bad =
        || anyhow!("--router {endpoint:?}: expected tls/HOST:PORT, e.g. tls/router.example:7447");
    let addr = endpoint.strip_prefix("tls/").ok_or_else(bad)?;
    let addr = addr.split('#').next().unwrap_or(addr);
    addr.rsplit_once(':')
        .and_then(|(_, p)| p.parse().ok())
        .ok_or_else(bad)
}

fn random_password() -> Result<String> {
    use ring::rand::SecureRandom as _;
    const ALPHABET: &[u8] = b"ABCDEFGHJKLMNPQRSTUVWXYZabcdefghijkmnopqrstuvwxyz23456789";
    let mut bytes = [0u8; 24];
    ring::rand::SystemRandom::new()
        .fill(&mut bytes)
        .map_err(|_| anyhow!("no system randomness for a password"))?;
    // 24 draws from 56 symbols (the modulo bias of 256 % 56 is below 0.2 bit in all).
    Ok(bytes
        .iter()
        .map(|b| ALPHABET[*b as usize % ALPHABET.len()] as char)
        .collect())
}

/// An identity's files as its configs name them.
struct Files {
    ca: String,
    cert: String,
    key: String,
    name: String,
}

impl Files {
    fn new(dir: &Path, name: &str) -> Self {
        let at = |f: String| dir.join(f).to_string_lossy().into_owned();
        Files {
            ca: at("ca.pem".into()),
            cert: at(format!("{name}.pem")),
            key: at(format!("{name}.key")),
            name: name.to_string(),
        }
    }
}

fn tls(files: &Files) -> Value {
    json!({
        "root_ca_certificate": files.ca,
        "listen_certificate": files.cert,
        "listen_private_key": files.key,
        "connect_certificate": files.cert,
        "connect_private_key": files.key,
        "enable_mtls": true,
        "close_link_on_expiration": true,
    })
}

pub fn client_config_text(dir: &Path, name: &str, router: &str, password: &str) -> String {
    render(&client_config(&Files::new(dir, name), router, password))
}

pub fn peer_config_text(dir: &Path, name: &str, password: &str, actors: u32) -> String {
    render(&peer_config(&Files::new(dir, name), dir, password, actors))
}

pub fn router_config_text(dir: &Path, port: u16, actors: u32) -> String {
    render(&router_config(dir, port, actors))
}

fn client_config(files: &Files, router: &str, password: &str) -> Value {
    json!({
        "mode": "client",
        "connect": { "endpoints": [router], "timeout_ms": 60000 },
        "scouting": { "multicast": { "enabled": false } },
        "transport": {
            "link": { "tls": tls(files) },
            "auth": { "usrpwd": { "user": files.name, "password": password } },
        },
    })
}

/// A peer checks whoever connects to it as the router does: its own
/// dictionary and the same access-control list.
fn peer_config(files: &Files, dir: &Path, password: &str, actors: u32) -> Value {
    json!({
        "mode": "peer",
        "scouting": { "multicast": { "enabled": false } },
        "transport": {
            "link": { "tls": tls(files) },
            "auth": { "usrpwd": {
                "user": files.name,
                "password": password,
                "dictionary_file": dir.join("passwords.txt").to_string_lossy(),
            } },
        },
        "access_control": access_control(actors),
    })
}

fn router_config(dir: &Path, port: u16, actors: u32) -> Value {
    let files = Files::new(dir, "router");
    json!({
        "mode": "router",
        "listen": { "endpoints": [format!("tls/0.0.0.0:{port}")] },
        "scouting": { "multicast": { "enabled": false } },
        "transport": {
            "link": { "tls": tls(&files) },
            "auth": { "usrpwd": {
                "dictionary_file": dir.join("passwords.txt").to_string_lossy(),
            } },
        },
        "access_control": access_control(actors),
    })
}

/// The keys (under `saferl/<run>/`) each identity may write: put, declare
/// a queryable and reply on (a latest-value board answers late joiners),
/// hold a liveliness token on. Everything else it may only read.
pub fn writable_keys(identity: &str) -> Vec<String> {
    let keys: Vec<String> = match identity {
        "learner" => [
            "weights/**",
            "control/**",
            "consumed",
            "state/**",
            "metrics/learner/*",
            "alive/learner/*",
        ]
        .map(String::from)
        .to_vec(),
        "reward-learner" => [
            "weights/**",
            "consumed",
            "state/**",
            "metrics/reward-learner/*",
            "alive/reward-learner/*",
        ]
        .map(String::from)
        .to_vec(),
        "planner" => ["plan", "imagined/*", "metrics/planner/*", "alive/planner/*"]
            .map(String::from)
            .to_vec(),
        "evaluator" => ["eval/*", "metrics/evaluator/*", "alive/evaluator/*"]
            .map(String::from)
            .to_vec(),
        "recorder" => vec!["alive/recorder/*".to_string()],
        actor => {
            let id = actor
                .strip_prefix("actor-")
                .expect("identities are roles or actor-<id>");
            ["spec", "exp", "episode", "metrics/actor", "alive/actor"]
                .iter()
                .map(|k| format!("{k}/{id}"))
                .collect()
        }
    };
    keys.into_iter().map(|k| format!("saferl/*/{k}")).collect()
}

/// zenoh's `access_control`: denied unless a rule allows it, per identity
/// (a subject is the certificate's common name and the user name both).
pub fn access_control(actors: u32) -> Value {
    let ids = identities(actors);
    let mut rules = vec![
        json!({
            "id": "read",
            "messages": ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": ["saferl/**"],
        }),
        json!({
            "id": "deliver",
            "messages": [
                "put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber",
            ],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": ["saferl/**"],
        }),
    ];
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    for id in &ids {
        rules.push(json!({
            "id": format!("{id}-writes"),
            "messages": ["put", "delete", "declare_queryable", "reply", "liveliness_token"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": writable_keys(id),
        }));
        subjects.push(json!({
            "id": id,
            "cert_common_names": [id],
            "usernames": [id],
        }));
        policies.push(json!({
            "rules": ["read", "deliver", format!("{id}-writes")],
            "subjects": [id],
        }));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

fn render(config: &Value) -> String {
    format!(
        "// Written by `saferl certs` (src/certs.rs); see broker-config/README.md.\n{}\n",
        serde_json::to_string_pretty(config).expect("a JSON value")
    )
}

fn write_file(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).with_context(|| format!("write {}", path.display()))
}

/// Keys and passwords: readable by their owner only, written whole or not at all.
fn write_secret(path: &Path, text: &str) -> Result<()> {
    use std::os::unix::fs::OpenOptionsExt as _;
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(&tmp)
        .with_context(|| format!("write {}", tmp.display()))?;
    f.write_all(text.as_bytes())
        .and_then(|_| f.sync_all())
        .with_context(|| format!("write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("write {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The password that stands in for an identity's own in the shipped templates.
    const TEMPLATE_PASSWORD: &str = "written-by-saferl-certs";

    /// The shipped templates are what this module writes, so they cannot drift.
    #[test]
    fn broker_config_templates_are_what_certs_writes() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let shipped =
            |f: &str| std::fs::read_to_string(root.join("broker-config").join(f)).unwrap();
        let dir = Path::new("certs");
        assert_eq!(
            shipped("tls-router.json5"),
            router_config_text(dir, 7447, 2)
        );
        assert_eq!(
            shipped("tls-client.json5"),
            client_config_text(dir, "learner", "tls/127.0.0.1:7447", TEMPLATE_PASSWORD)
        );
        assert_eq!(
            shipped("tls-peer.json5"),
            peer_config_text(dir, "learner", TEMPLATE_PASSWORD, 2)
        );
    }

    #[test]
    fn each_actor_writes_only_its_own_keys() {
        assert_eq!(
            writable_keys("actor-3"),
            [
                "saferl/*/spec/3",
                "saferl/*/exp/3",
                "saferl/*/episode/3",
                "saferl/*/metrics/actor/3",
                "saferl/*/alive/actor/3"
            ]
        );
        for id in identities(2) {
            let writes_weights = writable_keys(&id)
                .iter()
                .any(|k| k.contains("weights") || k.contains("control"));
            assert_eq!(writes_weights, id.contains("learner"), "{id}");
        }
    }

    #[test]
    fn a_bad_router_endpoint_is_named() {
        assert_eq!(router_port("tls/10.0.0.1:7447").unwrap(), 7447);
        let e = router_port("tcp/10.0.0.1:7447").unwrap_err().to_string();
        assert!(e.contains("tls/HOST:PORT"), "{e}");
    }

    #[test]
    fn passwords_differ() {
        let (a, b) = (random_password().unwrap(), random_password().unwrap());
        assert_eq!(a.len(), 24);
        assert_ne!(a, b);
    }
}
