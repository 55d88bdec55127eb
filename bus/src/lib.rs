//! saferl-bus: zenoh, the way every saferl role uses it: open a session for a mode,
//! publish messages, and receive them decoded and validated.
//!
//! Receiving goes through [`decode_counted`]: a payload that does not decode,
//! has the wrong dimensions, or holds NaN/inf is counted in [`Rejects`],
//! logged (rate-limited), and dropped; it never reaches the role.

use std::collections::BTreeMap;
use std::marker::PhantomData;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::{Session, Wait};

use saferl_wire::{self as wire, Kind, Message, WireError};

/// How a process joins zenoh.
#[derive(Clone, Debug, Default)]
pub struct NetOptions {
    /// "peer" (default), "client" or "router".
    pub mode: Option<String>,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// A zenoh JSON5 config file (e.g. from `broker-config/`); the options above override it.
    pub config_file: Option<PathBuf>,
    /// Multicast scouting (off unless asked: parallel runs must not cross-talk).
    pub multicast: bool,
}

impl NetOptions {
    /// One isolated in-process session: no listener, no scouting, no network.
    pub fn embedded() -> Self {
        NetOptions::default()
    }

    pub fn zenoh_config(&self) -> Result<zenoh::Config> {
        let mut c = match &self.config_file {
            Some(p) => zenoh::Config::from_file(p)
                .map_err(|e| anyhow!("zenoh config {}: {e}", p.display()))?,
            None => zenoh::Config::default(),
        };
        let set = |c: &mut zenoh::Config, k: &str, v: String| {
            c.insert_json5(k, &v)
                .map_err(|e| anyhow!("zenoh config key {k} = {v}: {e}"))
        };
        if let Some(mode) = &self.mode {
            if !matches!(mode.as_str(), "peer" | "client" | "router") {
                return Err(anyhow!(
                    "zenoh mode {mode:?}: allowed values are peer, client, router"
                ));
            }
            set(&mut c, "mode", format!("{mode:?}"))?;
            if mode == "client" && self.config_file.is_none() {
                // A client gives up at once by default; the router may start after us.
                set(&mut c, "connect/timeout_ms", "60000".into())?;
            }
        }
        if self.config_file.is_none() || !self.listen.is_empty() {
            set(
                &mut c,
                "listen/endpoints",
                serde_json::to_string(&self.listen)?,
            )?;
        }
        if self.config_file.is_none() || !self.connect.is_empty() {
            set(
                &mut c,
                "connect/endpoints",
                serde_json::to_string(&self.connect)?,
            )?;
        }
        if self.config_file.is_none() {
            // Gossip (on by default) lets peers that met at one rendezvous
            // endpoint find each other; multicast stays off unless asked for.
            set(
                &mut c,
                "scouting/multicast/enabled",
                self.multicast.to_string(),
            )?;
        }
        // zenoh takes messages of up to 1 GiB unless told otherwise; saferl's
        // largest (a LOOP ensemble's weights) are a few MB.
        if c.get_json("transport/link/rx/max_message_size")
            .ok()
            .as_deref()
            == Some(&ZENOH_DEFAULT_MAX_MESSAGE.to_string())
        {
            set(
                &mut c,
                "transport/link/rx/max_message_size",
                MAX_MESSAGE_BYTES.to_string(),
            )?;
        }
        check_build_features(&c).map_err(|e| match &self.config_file {
            Some(p) => anyhow!("zenoh config {}: {e}", p.display()),
            None => e,
        })?;
        Ok(c)
    }

    pub fn open(&self) -> Result<Session> {
        let config = self.zenoh_config()?;
        zenoh::open(config)
            .wait()
            .map_err(|e| anyhow!("cannot open a zenoh session: {e}"))
    }
}

/// The largest message a saferl session receives (zenoh's own default, left
/// in a config file, is 1 GiB; a config that sets another value keeps it).
/// A LOOP ensemble's weights, the largest messages saferl sends, are about
/// 4 MB; a 3 x 256 policy 0.6 MB.
pub const MAX_MESSAGE_BYTES: usize = 128 << 20;
const ZENOH_DEFAULT_MAX_MESSAGE: usize = 1 << 30;

/// The link protocols this build of zenoh has (the workspace's zenoh features).
pub const LINK_PROTOCOLS: [&str; 2] = ["tcp", "tls"];

/// A config that asks for something this build of zenoh lacks is an error,
/// not a setting zenoh would silently ignore: a router that was meant to
/// authenticate by public key, or to listen on QUIC, must not come up
/// without it.
fn check_build_features(c: &zenoh::Config) -> Result<()> {
    let get = |key: &str| -> serde_json::Value {
        c.get_json(key)
            .ok()
            .and_then(|j| serde_json::from_str(&j).ok())
            .unwrap_or(serde_json::Value::Null)
    };
    let built = LINK_PROTOCOLS.join(", ");
    for side in ["listen", "connect"] {
        // A list, or a list per mode ({ router: [...], peer: [...] }).
        let endpoints = get(&format!("{side}/endpoints"));
        let mut all = Vec::new();
        match &endpoints {
            serde_json::Value::Array(v) => all.extend(v.iter().cloned()),
            serde_json::Value::Object(m) => {
                for v in m.values() {
                    all.extend(v.as_array().into_iter().flatten().cloned());
                }
            }
            _ => {}
        }
        for e in all.iter().filter_map(|e| e.as_str()) {
            let protocol = e.split('/').next().unwrap_or_default();
            if !LINK_PROTOCOLS.contains(&protocol) {
                return Err(anyhow!(
                    "{side}/endpoints: {e:?} needs zenoh's {protocol} transport, which this \
                     build lacks (it has {built})"
                ));
            }
        }
    }
    if let serde_json::Value::Array(v) = get("transport/link/protocols") {
        for p in v.iter().filter_map(|p| p.as_str()) {
            if !LINK_PROTOCOLS.contains(&p) {
                return Err(anyhow!(
                    "transport/link/protocols: {p:?} is not in this build (it has {built})"
                ));
            }
        }
    }
    if let serde_json::Value::Object(m) = get("transport/auth/pubkey") {
        if let Some((k, _)) = m.iter().find(|(_, v)| !v.is_null()) {
            return Err(anyhow!(
                "transport/auth/pubkey/{k}: public-key authentication (zenoh's auth_pubkey) \
                 is not in this build; it has TLS client certificates and user/password \
                 (transport/auth/usrpwd)"
            ));
        }
    }
    if get("transport/unicast/compression/enabled") == serde_json::Value::Bool(true) {
        return Err(anyhow!(
            "transport/unicast/compression/enabled: compression is not in this build"
        ));
    }
    if get("plugins_loading/enabled") == serde_json::Value::Bool(true) {
        return Err(anyhow!(
            "plugins_loading/enabled: plugins are not in this build; run zenohd for them"
        ));
    }
    Ok(())
}

/// Counts of rejected payloads by cause, shared by a role's subscribers.
#[derive(Default, Debug)]
pub struct Rejects {
    counts: Mutex<BTreeMap<&'static str, u64>>,
    total: AtomicU64,
}

impl Rejects {
    pub fn new() -> Arc<Self> {
        Arc::new(Rejects::default())
    }

    /// Count and log; the log is rate-limited so a hostile flood cannot fill the disk.
    pub fn reject(&self, key: &str, error: &WireError) {
        let n = self.total.fetch_add(1, Ordering::Relaxed) + 1;
        *self
            .counts
            .lock()
            .unwrap()
            .entry(error.label())
            .or_default() += 1;
        if n <= 10 || n.is_power_of_two() {
            tracing::warn!(key, %error, rejected_total = n, "rejected a payload");
        }
    }

    pub fn total(&self) -> u64 {
        self.total.load(Ordering::Relaxed)
    }

    pub fn by_cause(&self) -> BTreeMap<&'static str, u64> {
        self.counts.lock().unwrap().clone()
    }
}

/// A receiver's own check of a decoded message and the key it came on
/// (dimensions against its environment, the actor id against the key, ...).
pub type Check<M> = dyn Fn(&str, &M) -> Result<(), WireError> + Send + Sync;

/// Accept every message that decodes and validates.
pub fn any<M>(_: &str, _: &M) -> Result<(), WireError> {
    Ok(())
}

/// Decode a payload as `M`, apply `check`, count and log a rejection.
pub fn decode_counted<M: Message>(
    key: &str,
    bytes: &[u8],
    rejects: &Rejects,
    check: &Check<M>,
) -> Option<M> {
    match wire::decode::<M>(bytes).and_then(|m| check(key, &m).map(|_| m)) {
        Ok(m) => Some(m),
        Err(e) => {
            rejects.reject(key, &e);
            None
        }
    }
}

/// A publisher of one message type on one key. Reliable and blocking under
/// congestion: transitions and weights are never silently dropped.
pub struct Outbox<M> {
    publisher: Publisher<'static>,
    _m: PhantomData<fn(&M)>,
}

impl<M: Message> Outbox<M> {
    pub fn new(session: &Session, key: String) -> Result<Self> {
        let priority = match M::KIND {
            Kind::Control | Kind::PlanRequest | Kind::PlanReply => Priority::InteractiveHigh,
            _ => Priority::Data,
        };
        let publisher = session
            .declare_publisher(key.clone())
            .congestion_control(CongestionControl::Block)
            .priority(priority)
            .wait()
            .map_err(|e| anyhow!("declare publisher {key}: {e}"))?;
        Ok(Outbox {
            publisher,
            _m: PhantomData,
        })
    }

    pub fn send(&self, msg: &M) -> Result<()> {
        self.send_bytes(wire::encode(msg))
    }

    /// Publish an already-encoded message of this type.
    fn send_bytes(&self, bytes: Vec<u8>) -> Result<()> {
        self.publisher
            .put(bytes)
            .wait()
            .map_err(|e| anyhow!("publish on {}: {e}", self.publisher.key_expr()))
    }
}

/// A received message and the key it came on.
pub struct Received<M> {
    pub key: String,
    pub msg: M,
}

/// How long an [`Inbox`] that is full holds zenoh's callback (and so the
/// link it came on) before it drops the message: well under the 5 s after
/// which zenoh closes a link whose blocked messages wait (losing what was
/// queued, uncounted).
pub const INBOX_PATIENCE: Duration = Duration::from_secs(2);

/// A bounded queue of decoded messages: a full queue holds the sender back
/// (backpressure) for at most [`INBOX_PATIENCE`], then drops the message,
/// counted (`overload`) and logged. Sized so that a run's own traffic
/// never fills it (the actors' lag limit bounds theirs), a full one means
/// a flood.
pub struct Inbox<M> {
    rx: Receiver<Received<M>>,
    _sub: Subscriber<()>,
}

impl<M: Message + Send + 'static> Inbox<M> {
    pub fn new(
        session: &Session,
        key_expr: String,
        capacity: usize,
        rejects: Arc<Rejects>,
        check: impl Fn(&str, &M) -> Result<(), WireError> + Send + Sync + 'static,
    ) -> Result<Self> {
        let (tx, rx): (SyncSender<Received<M>>, _) = sync_channel(capacity);
        let sub = session
            .declare_subscriber(key_expr.clone())
            .callback(move |sample| {
                let key = sample.key_expr().as_str();
                let bytes = sample.payload().to_bytes();
                if let Some(msg) = decode_counted::<M>(key, &bytes, &rejects, &check) {
                    let mut item = Received {
                        key: key.to_string(),
                        msg,
                    };
                    let deadline = Instant::now() + INBOX_PATIENCE;
                    loop {
                        match tx.try_send(item) {
                            // Disconnected: the role is shutting down.
                            Ok(()) | Err(TrySendError::Disconnected(_)) => break,
                            Err(TrySendError::Full(back)) if Instant::now() < deadline => {
                                item = back;
                                std::thread::sleep(Duration::from_millis(1));
                            }
                            Err(TrySendError::Full(_)) => {
                                let e = WireError::Overload(format!(
                                    "the inbox of {capacity} messages stayed full for {INBOX_PATIENCE:?}"
                                ));
                                rejects.reject(key, &e);
                                break;
                            }
                        }
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow!("subscribe {key_expr}: {e}"))?;
        Ok(Inbox { rx, _sub: sub })
    }

    pub fn try_recv(&self) -> Option<Received<M>> {
        self.rx.try_recv().ok()
    }

    pub fn recv_timeout(&self, timeout: Duration) -> Option<Received<M>> {
        self.rx.recv_timeout(timeout).ok()
    }
}

/// The latest message on a key (e.g. weights, acks): a newer one replaces an
/// older one, and delivery never blocks the publisher.
/// What a subscriber does with one (key, payload).
type OnPayload = dyn Fn(&str, &[u8]) + Send + Sync;

pub struct Latest<T> {
    slot: Arc<(Mutex<Option<T>>, Condvar)>,
    /// How often the value was forgotten ([`Latest::forget_when_gone`]).
    forgotten: Arc<std::sync::atomic::AtomicU64>,
    _sub: Subscriber<()>,
    /// What asks its publisher again (shared with [`Members::ask_on_join`]).
    asker: Arc<Asker>,
}

/// A held (key, payload).
type Held = Arc<Mutex<Option<(String, Vec<u8>)>>>;

/// Asks a [`Latest`]'s publisher for its current message.
struct Asker {
    session: Session,
    key_expr: String,
    offer: Arc<OnPayload>,
    /// The last message held back as [`WireError::Early`], offered again
    /// when its sender is known ([`Members::ask_on_join`]).
    held: Held,
}

impl Asker {
    /// The held message offered again, then the publisher asked.
    fn ask(&self) -> Result<()> {
        // Taken first: offering it may hold it again.
        let held = self.held.lock().unwrap().take();
        if let Some((key, bytes)) = held {
            (self.offer)(&key, &bytes);
        }
        let on_reply = self.offer.clone();
        self.session
            .get(self.key_expr.clone())
            .callback(move |reply| {
                if let Ok(sample) = reply.result() {
                    on_reply(sample.key_expr().as_str(), &sample.payload().to_bytes());
                }
            })
            .timeout(Duration::from_secs(2))
            .wait()
            .map_err(|e| anyhow!("query {}: {e}", self.key_expr))?;
        Ok(())
    }
}

/// Whether weights stamped `new` = (learner, version) replace weights
/// stamped `old`: a later version from the same learner, or any from
/// another of the run's learners (a restarted one counts its versions
/// anew). With weights taken only from the run's learners
/// ([`Learners::check`]), a forged `u64::MAX` version from a stranger is
/// rejected, never installed for good.
pub fn replaces(old: (u32, u64), new: (u32, u64)) -> bool {
    new.0 != old.0 || new.1 > old.1
}

/// A value made from a learner's weights, with the stamp that orders it
/// ([`replaces`]).
#[derive(Clone)]
pub struct Stamped<T> {
    pub learner: u32,
    pub version: u64,
    pub value: T,
}

impl<T> Stamped<T> {
    /// Whether `new` replaces `old`.
    pub fn replaces(old: &Self, new: &Self) -> bool {
        replaces((old.learner, old.version), (new.learner, new.version))
    }
}

impl<T: Clone + Send + 'static> Latest<Stamped<T>> {
    /// A copy of the current value, without its stamp.
    pub fn value(&self) -> Option<T> {
        self.with(|v| v.map(|s| s.value.clone()))
    }
}

impl<M: Message + Send + 'static> Latest<M> {
    /// Subscribe to `key_expr`, then ask for the current message (a late
    /// joiner gets it from the publisher's [`Board`] instead of waiting for
    /// the next publication). `newer(old, new)` decides whether `new`
    /// replaces `old` (e.g. a higher version).
    pub fn new(
        session: &Session,
        key_expr: String,
        rejects: Arc<Rejects>,
        check: impl Fn(&str, &M) -> Result<(), WireError> + Send + Sync + 'static,
        newer: impl Fn(&M, &M) -> bool + Send + Sync + 'static,
    ) -> Result<Self> {
        let keep = move |key: &str, msg: M| check(key, &msg).map(|_| msg);
        Latest::built(session, key_expr, rejects, keep, newer)
    }
}

impl<T: Send + 'static> Latest<T> {
    /// [`Latest::new`] keeping what `build` makes of each message instead
    /// (e.g. a network packed for the planner), built in the subscriber's
    /// callback so that readers never wait for it. A message that does not
    /// decode or build is a rejection, counted and logged.
    pub fn built<M: Message + Send + 'static>(
        session: &Session,
        key_expr: String,
        rejects: Arc<Rejects>,
        build: impl Fn(&str, M) -> Result<T, WireError> + Send + Sync + 'static,
        newer: impl Fn(&T, &T) -> bool + Send + Sync + 'static,
    ) -> Result<Self> {
        let slot: Arc<(Mutex<Option<T>>, Condvar)> = Arc::new((Mutex::new(None), Condvar::new()));
        let held: Held = Default::default();
        let offer: Arc<OnPayload> = {
            let s = slot.clone();
            let held = held.clone();
            Arc::new(move |key: &str, bytes: &[u8]| {
                let Some(msg) = decode_counted::<M>(key, bytes, &rejects, &any) else {
                    return;
                };
                match build(key, msg) {
                    Ok(value) => {
                        let mut cur = s.0.lock().unwrap();
                        if cur.as_ref().is_none_or(|old| newer(old, &value)) {
                            *cur = Some(value);
                            s.1.notify_all();
                        }
                    }
                    Err(WireError::Early(_)) => {
                        *held.lock().unwrap() = Some((key.to_string(), bytes.to_vec()));
                    }
                    Err(e) => rejects.reject(key, &e),
                }
            })
        };
        let on_sample = offer.clone();
        let sub = session
            .declare_subscriber(key_expr.clone())
            .callback(move |sample| {
                on_sample(sample.key_expr().as_str(), &sample.payload().to_bytes());
            })
            .wait()
            .map_err(|e| anyhow!("subscribe {key_expr}: {e}"))?;
        let latest = Latest {
            slot,
            forgotten: Default::default(),
            _sub: sub,
            asker: Arc::new(Asker {
                session: session.clone(),
                key_expr,
                offer,
                held,
            }),
        };
        latest.ask()?;
        Ok(latest)
    }

    /// Ask for the current message again: after the publisher has been
    /// seen to join (a query sent before routes to it exist finds nothing,
    /// and its first publication may have gone by).
    pub fn ask(&self) -> Result<()> {
        self.asker.ask()
    }

    /// Forget the current value whenever the publisher whose liveliness
    /// token matches `alive_key` leaves, so that its successor's messages
    /// are taken whatever their versions: a learner restarted without
    /// `--resume` counts its versions from 1 again, a resumed one from its
    /// checkpoint's. Keep the returned subscriber as long as this.
    pub fn forget_when_gone(&self, alive_key: &str) -> Result<Subscriber<()>> {
        let slot = self.slot.clone();
        let forgotten = self.forgotten.clone();
        let key = self.asker.key_expr.clone();
        self.asker
            .session
            .liveliness()
            .declare_subscriber(alive_key)
            // Tokens already there too: a publisher that joined before this
            // subscriber must be seen to leave.
            .history(true)
            .callback(move |sample| {
                if sample.kind() == zenoh::sample::SampleKind::Delete {
                    tracing::info!("{} left: forgetting the last {key}", sample.key_expr());
                    *slot.0.lock().unwrap() = None;
                    forgotten.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    slot.1.notify_all();
                }
            })
            .wait()
            .map_err(|e| anyhow!("liveliness subscriber {alive_key}: {e}"))
    }

    /// How many times the value was forgotten because its publisher left.
    pub fn forgotten(&self) -> u64 {
        self.forgotten.load(std::sync::atomic::Ordering::SeqCst)
    }

    /// Apply `f` to the current value, if any.
    pub fn with<R>(&self, f: impl FnOnce(Option<&T>) -> R) -> R {
        f(self.slot.0.lock().unwrap().as_ref())
    }

    /// A copy of the current value (for shared pointers: the pointer).
    pub fn get(&self) -> Option<T>
    where
        T: Clone,
    {
        self.with(|v| v.cloned())
    }

    /// Wait until `ready(current)` holds or the timeout passes; returns whether it held.
    pub fn wait_until(&self, timeout: Duration, mut ready: impl FnMut(Option<&T>) -> bool) -> bool {
        let deadline = Instant::now() + timeout;
        let mut cur = self.slot.0.lock().unwrap();
        loop {
            if ready(cur.as_ref()) {
                return true;
            }
            let now = Instant::now();
            if now >= deadline {
                return false;
            }
            cur = self.slot.1.wait_timeout(cur, deadline - now).unwrap().0;
        }
    }
}

/// A publisher of a message whose latest value matters (weights, specs):
/// every publication also becomes the answer to queries on its key, so a
/// role that joins late gets the current value at once (see [`Latest::new`]).
pub struct Board<M> {
    outbox: Outbox<M>,
    latest: Arc<Mutex<Option<Vec<u8>>>>,
    _queryable: zenoh::query::Queryable<()>,
}

impl<M: Message> Board<M> {
    pub fn new(session: &Session, key: String) -> Result<Self> {
        let latest: Arc<Mutex<Option<Vec<u8>>>> = Arc::new(Mutex::new(None));
        let l = latest.clone();
        let queryable = session
            .declare_queryable(key.clone())
            .callback(move |query| {
                if let Some(bytes) = l.lock().unwrap().clone() {
                    let key = query.key_expr().clone();
                    if let Err(e) = query.reply(key, bytes).wait() {
                        tracing::warn!("reply to a query on {}: {e}", query.key_expr());
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow!("declare queryable {key}: {e}"))?;
        Ok(Board {
            outbox: Outbox::new(session, key)?,
            latest,
            _queryable: queryable,
        })
    }

    pub fn publish(&self, msg: &M) -> Result<()> {
        let bytes = wire::encode(msg);
        *self.latest.lock().unwrap() = Some(bytes.clone());
        self.outbox.send_bytes(bytes)
    }
}

/// Wait until a liveliness token matching `key_expr` exists (a role has joined).
pub fn wait_for_liveliness(session: &Session, key_expr: &str, timeout: Duration) -> Result<bool> {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        let replies = session
            .liveliness()
            .get(key_expr)
            .timeout(Duration::from_millis(500))
            .wait()
            .map_err(|e| anyhow!("liveliness query {key_expr}: {e}"))?;
        if replies
            .recv_timeout(Duration::from_millis(600))
            .ok()
            .flatten()
            .is_some()
        {
            return Ok(true);
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Ok(false)
}

/// The members of one role of a run (its learners, its planners), known
/// by the id that ends their liveliness tokens (`<prefix>/alive/<role>/<id>`,
/// a learner's incarnation): every one seen since this process joined,
/// gone or not (a learner's stop may overtake the end of its token).
/// Stops and weights are taken only from the run's learners, plans only
/// from its planners: a stop recorded in another run, an acknowledgement
/// republished on `control/stop`, a stop, weights or a plan naming one
/// that never joined are rejected. (Against a peer that copies a live
/// member's id the guard must be zenoh's own TLS and access control.)
#[derive(Clone)]
pub struct Members {
    /// The role, for what it says.
    role: String,
    presence: Arc<Mutex<Presence>>,
    /// Run (each on a thread of its own) whenever a member joins.
    on_join: Arc<Mutex<Vec<Hook>>>,
    _sub: Arc<Subscriber<()>>,
}

/// A run's learners.
pub type Learners = Members;

/// What runs when a member joins.
type Hook = Arc<dyn Fn() + Send + Sync>;

/// The most ids a [`Members`] asks zenoh about.
const MAX_ASKED: usize = 1024;

/// Which members were ever seen and which hold a token now, and since
/// when none does.
#[derive(Default)]
struct Presence {
    seen: std::collections::BTreeSet<u32>,
    /// Ids asked about ([`Members::check_asking`]), at most [`MAX_ASKED`].
    asked: std::collections::BTreeSet<u32>,
    alive: std::collections::BTreeSet<u32>,
    none_since: Option<Instant>,
    said: bool,
}

impl Members {
    /// Watch the tokens under `alive_expr` (`<prefix>/alive/<role>/*`).
    pub fn watch(session: &Session, alive_expr: &str) -> Result<Self> {
        let role = alive_expr
            .rsplit('/')
            .nth(1)
            .unwrap_or("member")
            .to_string();
        let presence: Arc<Mutex<Presence>> = Default::default();
        let on_join: Arc<Mutex<Vec<Hook>>> = Default::default();
        let (p, hooks) = (presence.clone(), on_join.clone());
        let sub = session
            .liveliness()
            .declare_subscriber(alive_expr)
            .history(true)
            .callback(move |sample| {
                let incarnation = sample.key_expr().as_str().rsplit('/').next();
                let Some(id) = incarnation.and_then(|id| id.parse::<u32>().ok()) else {
                    return;
                };
                let mut p = p.lock().unwrap();
                if sample.kind() == zenoh::sample::SampleKind::Put {
                    let new = p.seen.insert(id);
                    p.alive.insert(id);
                    p.none_since = None;
                    p.said = false;
                    drop(p);
                    if new {
                        // Off zenoh's callback thread: a hook may query.
                        for hook in hooks.lock().unwrap().iter().cloned() {
                            std::thread::spawn(move || hook());
                        }
                    }
                } else if p.alive.remove(&id) && p.alive.is_empty() {
                    p.none_since = Some(Instant::now());
                }
            })
            .wait()
            .map_err(|e| anyhow!("liveliness subscriber {alive_expr}: {e}"))?;
        Ok(Members {
            role,
            presence,
            on_join,
            _sub: Arc::new(sub),
        })
    }

    /// Ask `latest` for its current message again whenever a member joins:
    /// a learner's weights can overtake its liveliness token, and are then
    /// rejected as a stranger's; its board answers again once it is known.
    pub fn ask_on_join<T: Send + 'static>(&self, latest: &Latest<T>) {
        let ask = latest.asker.clone();
        let hook: Hook = Arc::new(move || {
            if let Err(e) = ask.ask() {
                tracing::warn!("{e:#}");
            }
        });
        self.on_join.lock().unwrap().push(hook.clone());
        // One that joined before the hook was there: what it sent may be
        // held already (asking twice does no harm).
        if !self.presence.lock().unwrap().seen.is_empty() {
            std::thread::spawn(move || hook());
        }
    }

    /// Whether every member this process saw has left the run more than
    /// `grace` ago and none has come since (a learner killed, its host
    /// gone): a role following a learner should end. Never before one has
    /// joined. Says so once.
    pub fn gone_for_longer_than(&self, grace: Duration) -> bool {
        let mut p = self.presence.lock().unwrap();
        let gone = p.none_since.is_some_and(|t| t.elapsed() > grace);
        if gone && !p.said {
            p.said = true;
            tracing::warn!(
                "the {} left the run without a stop and none came back within {grace:?}; \
                 ending (--wait-for-learner waits for one)",
                self.role
            );
        }
        gone
    }

    /// Whether every member this process saw has left (and one was seen).
    pub fn all_left(&self) -> bool {
        self.presence.lock().unwrap().none_since.is_some()
    }

    /// Accept `id` only if it is one of the run's.
    pub fn check(&self, id: u32) -> Result<(), WireError> {
        if self.presence.lock().unwrap().seen.contains(&id) {
            Ok(())
        } else {
            Err(WireError::Unauthorised(format!(
                "from {} {id}, which never joined this run",
                self.role
            )))
        }
    }

    /// [`Members::check`] for what a role acts on (weights): from an id not
    /// seen while none has been, [`WireError::Early`] (a [`Latest`] holds
    /// it until one joins); once one has, a stranger's is rejected.
    pub fn check_sender(&self, id: u32) -> Result<(), WireError> {
        if self.presence.lock().unwrap().seen.is_empty() {
            return Err(WireError::Early(format!(
                "from {} {id}, before any joined",
                self.role
            )));
        }
        self.check(id)
    }

    /// [`Members::check`], but accepting any id while none has been seen
    /// (for a role that cannot ask again for what it rejects).
    pub fn check_unless_none_seen(&self, id: u32) -> Result<(), WireError> {
        if self.presence.lock().unwrap().seen.is_empty() {
            return Ok(());
        }
        self.check(id)
    }

    /// [`Members::check`], asking zenoh (for up to `patience`) whether a
    /// token of `id` is there when this process has not yet seen it (its
    /// first message can overtake its token). Not in a zenoh callback.
    pub fn check_asking(
        &self,
        session: &Session,
        alive_expr: &str,
        id: u32,
        patience: Duration,
    ) -> Result<(), WireError> {
        let unseen = match self.check(id) {
            Ok(()) => return Ok(()),
            Err(e) => e,
        };
        // Asked once, and about a bounded number: a stranger's every
        // message must not cost a query.
        {
            let mut p = self.presence.lock().unwrap();
            if p.asked.len() >= MAX_ASKED || !p.asked.insert(id) {
                return Err(unseen);
            }
        }
        let key = format!("{}/{id}", alive_expr.trim_end_matches("/*"));
        match wait_for_liveliness(session, &key, patience) {
            Ok(true) => {
                self.presence.lock().unwrap().seen.insert(id);
                Ok(())
            }
            _ => Err(unseen),
        }
    }

    /// `value`, made from weights of `learner`'s `version`, if `learner` is
    /// one of the run's.
    pub fn stamp<T>(&self, learner: u32, version: u64, value: T) -> Result<Stamped<T>, WireError> {
        self.check_sender(learner).map(|()| Stamped {
            learner,
            version,
            value,
        })
    }

    /// The run's stop on `stop_key`, taken only from these learners.
    pub fn stop_latest(
        &self,
        session: &Session,
        stop_key: String,
        rejects: Arc<Rejects>,
    ) -> Result<Latest<wire::Control>> {
        Latest::new(session, stop_key, rejects, self.stop_check(), |_, _| true)
    }

    /// The check for `control/stop`: a stop, from one of the run's learners.
    pub fn stop_check(
        &self,
    ) -> impl Fn(&str, &wire::Control) -> Result<(), WireError> + Send + Sync + 'static {
        let learners = self.clone();
        move |_, msg| match msg {
            wire::Control::Stop { learner, .. } => learners.check(*learner),
            other => Err(WireError::Unauthorised(format!(
                "{} on the stop key",
                other.name()
            ))),
        }
    }
}

/// Declare this process's liveliness token for `key`; it lives as long as the returned value.
pub fn declare_alive(session: &Session, key: String) -> Result<zenoh::liveliness::LivelinessToken> {
    session
        .liveliness()
        .declare_token(key.clone())
        .wait()
        .map_err(|e| anyhow!("liveliness token {key}: {e}"))
        .context("joining the run")
}

#[cfg(test)]
mod tests {
    use super::*;
    use saferl_wire::Metrics;

    fn metrics(step: u64) -> Metrics {
        Metrics {
            role: "test".into(),
            id: 0,
            env_steps: step,
            updates: 0,
            wall_s: 0.0,
            values: vec![],
        }
    }

    /// A late joiner gets the latest value from the board at once; later
    /// publications replace it; hostile bytes on the key are counted, not kept.
    #[test]
    fn late_joiners_get_the_latest_value_and_bad_payloads_are_counted() {
        let session = NetOptions::embedded().open().unwrap();
        let board: Board<Metrics> = Board::new(&session, "saferl/t/weights/x".into()).unwrap();
        board.publish(&metrics(1)).unwrap();
        board.publish(&metrics(2)).unwrap();
        let rejects = Rejects::new();
        let latest: Latest<Metrics> = Latest::new(
            &session,
            "saferl/t/weights/x".into(),
            rejects.clone(),
            any,
            |old: &Metrics, new: &Metrics| new.env_steps > old.env_steps,
        )
        .unwrap();
        assert!(latest.wait_until(Duration::from_secs(5), |m| m
            .is_some_and(|m| m.env_steps == 2)));
        // Header says this schema and kind Transitions: a wrong kind for this key.
        session
            .put(
                "saferl/t/weights/x",
                vec![saferl_wire::SCHEMA_VERSION as u8, 2, 3],
            )
            .wait()
            .unwrap();
        board.publish(&metrics(3)).unwrap();
        assert!(latest.wait_until(Duration::from_secs(5), |m| m
            .is_some_and(|m| m.env_steps == 3)));
        assert_eq!(rejects.total(), 1);
        assert_eq!(rejects.by_cause().get("kind"), Some(&1));
    }

    /// A publisher that leaves takes its versions with it: what its
    /// successor publishes is taken even with a lower version.
    #[test]
    fn a_successor_is_heard_whatever_its_versions() {
        let session = NetOptions::embedded().open().unwrap();
        let key = "saferl/t2/weights/x".to_string();
        let latest: Latest<Metrics> = Latest::new(
            &session,
            key.clone(),
            Rejects::new(),
            any,
            |old: &Metrics, new: &Metrics| new.env_steps > old.env_steps,
        )
        .unwrap();
        let _forget = latest
            .forget_when_gone("saferl/t2/alive/learner/*")
            .unwrap();
        let first = declare_alive(&session, "saferl/t2/alive/learner/0".into()).unwrap();
        let board: Board<Metrics> = Board::new(&session, key.clone()).unwrap();
        board.publish(&metrics(50)).unwrap();
        assert!(latest.wait_until(Duration::from_secs(5), |m| m
            .is_some_and(|m| m.env_steps == 50)));
        // Without a leave, a lower version is ignored.
        board.publish(&metrics(3)).unwrap();
        std::thread::sleep(Duration::from_millis(300));
        assert_eq!(latest.get().map(|m| m.env_steps), Some(50));
        drop(first);
        drop(board);
        assert!(latest.wait_until(Duration::from_secs(5), |m| m.is_none()));
        assert_eq!(latest.forgotten(), 1);
        let _second = declare_alive(&session, "saferl/t2/alive/learner/0".into()).unwrap();
        let board: Board<Metrics> = Board::new(&session, key).unwrap();
        board.publish(&metrics(1)).unwrap();
        assert!(latest.wait_until(Duration::from_secs(5), |m| m
            .is_some_and(|m| m.env_steps == 1)));
    }

    /// A full inbox holds zenoh's callback (here the publishing thread
    /// itself, on one session) for at most its patience, then drops the
    /// message, counted as an overload: the sender is never blocked for good.
    #[test]
    fn a_full_inbox_drops_after_its_patience_and_counts_it() {
        let session = NetOptions::embedded().open().unwrap();
        let key = "saferl/t3/metrics/x".to_string();
        let rejects = Rejects::new();
        let inbox: Inbox<Metrics> =
            Inbox::new(&session, key.clone(), 1, rejects.clone(), any).unwrap();
        let out: Outbox<Metrics> = Outbox::new(&session, key).unwrap();
        let t = Instant::now();
        for step in 1..=3 {
            out.send(&metrics(step)).unwrap();
        }
        let waited = t.elapsed();
        assert!(
            waited >= 2 * INBOX_PATIENCE && waited < 2 * INBOX_PATIENCE + Duration::from_secs(2),
            "{waited:?}"
        );
        assert_eq!(rejects.by_cause().get("overload"), Some(&2));
        assert_eq!(inbox.try_recv().unwrap().msg.env_steps, 1);
        assert!(inbox.try_recv().is_none());
    }

    #[test]
    fn a_config_asking_for_what_the_build_lacks_is_an_error() {
        let dir = std::env::temp_dir().join(format!("saferl-bus-features-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let cases = [
            (
                r#"{ listen: { endpoints: ["quic/0.0.0.0:7447"] } }"#,
                "quic",
            ),
            (
                r#"{ listen: { endpoints: { router: ["tcp/0.0.0.0:7447"], peer: ["ws/0.0.0.0:7448"] } } }"#,
                "ws",
            ),
            (
                r#"{ transport: { auth: { pubkey: { known_keys_file: "keys.txt" } } } }"#,
                "auth_pubkey",
            ),
            (
                r#"{ transport: { unicast: { compression: { enabled: true } } } }"#,
                "compression",
            ),
        ];
        for (i, (text, named)) in cases.iter().enumerate() {
            let path = dir.join(format!("c{i}.json5"));
            std::fs::write(&path, text).unwrap();
            let e = NetOptions {
                config_file: Some(path.clone()),
                ..Default::default()
            }
            .zenoh_config()
            .unwrap_err()
            .to_string();
            assert!(
                e.contains(named) && e.contains(&format!("c{i}.json5")),
                "{e}"
            );
        }
        // What the build has passes: TLS endpoints and user/password.
        let path = dir.join("ok.json5");
        std::fs::write(
            &path,
            r#"{ listen: { endpoints: ["tls/127.0.0.1:0", "tcp/127.0.0.1:0"] },
                 transport: { auth: { usrpwd: { user: "a", password: "b" } } } }"#,
        )
        .unwrap();
        NetOptions {
            config_file: Some(path),
            ..Default::default()
        }
        .zenoh_config()
        .unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn bad_zenoh_options_are_named() {
        let e = NetOptions {
            mode: Some("hub".into()),
            ..Default::default()
        }
        .zenoh_config()
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("hub") && e.contains("peer, client, router"),
            "{e}"
        );
    }
}
