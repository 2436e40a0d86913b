//! Which processes a receiver takes samples from.
//!
//! Every iceoryx2 sample names the node that sent it, and a node id carries the pid of the process that created
//! it. A [`PublisherFilter`] trusts one process tree: its root (the supervisor) and the root's children (the
//! processes it launched). A sample of any other process (a stray tool, a second stack started by hand with the
//! same run tag, a forger) is dropped before its contents are looked at, so it can neither poison a receiver's
//! seq gate nor be applied.
//!
//! This guards against processes that use iceoryx2's API. It is not authentication: a process of the same user
//! can write the shared memory directly, or ptrace the stack.

use std::sync::atomic::{AtomicU32, Ordering};

/// Node ids a filter remembers its verdict for; a stack has a handful of publishers per topic.
const CACHE_LEN: usize = 8;

/// Processes every filter of this process trusts outside its tree: the external processes the supervisor named
/// on its trust topic ([`trust_process`]). 0: a free slot.
static TRUSTED_HERE: [AtomicU32; TRUSTED_HERE_LEN] = [const { AtomicU32::new(0) }; TRUSTED_HERE_LEN];
/// Bumped whenever a pid joins [`TRUSTED_HERE`]: a filter then forgets the verdicts it gave against processes.
static TRUSTED_HERE_GENERATION: AtomicU32 = AtomicU32::new(0);
/// Three roles, each replaced a few times in a run (a process that dies and comes back has a new pid).
const TRUSTED_HERE_LEN: usize = 16;

/// Makes every [`PublisherFilter`] of this process that has a tree trust process `pid` as well, from its next
/// sample on (the oldest pid named before gives way when all slots are taken). Lock-free and allocation-free: the
/// cycle calls it.
pub fn trust_process(pid: u32) {
    if pid == 0 || TRUSTED_HERE.iter().any(|slot| slot.load(Ordering::Acquire) == pid) {
        return;
    }
    let generation = TRUSTED_HERE_GENERATION.load(Ordering::Acquire);
    let slot = TRUSTED_HERE.iter().find(|slot| slot.load(Ordering::Acquire) == 0);
    let slot = slot.unwrap_or(&TRUSTED_HERE[generation as usize % TRUSTED_HERE_LEN]);
    slot.store(pid, Ordering::Release);
    TRUSTED_HERE_GENERATION.fetch_add(1, Ordering::AcqRel);
}

fn trusted_here(pid: u32) -> bool {
    pid != 0 && TRUSTED_HERE.iter().any(|slot| slot.load(Ordering::Acquire) == pid)
}

/// Decides, once per publishing node, whether its samples are taken.
#[derive(Debug, Clone)]
pub struct PublisherFilter {
    /// The trusted tree's root pid; `None` trusts every publisher.
    root: Option<u32>,
    cache: [Option<(u128, bool)>; CACHE_LEN],
    /// Next cache slot to overwrite.
    next: usize,
    /// Processes trusted outside the tree: external processes the supervisor adopted (0: none).
    adopted: [u32; ADOPTED_LEN],
    /// Only `root` itself, not its children.
    root_only: bool,
    /// The [`TRUSTED_HERE_GENERATION`] the cached verdicts were given in.
    generation: u32,
}

/// Processes outside the tree a filter can trust: one per role, and room for a replaced instance.
const ADOPTED_LEN: usize = 4;

impl PublisherFilter {
    /// Takes samples of every publisher.
    pub const fn any() -> Self {
        Self {
            root: None,
            cache: [None; CACHE_LEN],
            next: 0,
            adopted: [0; ADOPTED_LEN],
            root_only: false,
            generation: 0,
        }
    }

    /// Takes samples of process `root` and of the processes whose parent is `root`.
    pub const fn tree_of(root: u32) -> Self {
        Self {
            root: Some(root),
            cache: [None; CACHE_LEN],
            next: 0,
            adopted: [0; ADOPTED_LEN],
            root_only: false,
            generation: 0,
        }
    }

    /// Takes samples of process `pid` alone: not its children, nor the processes named by [`trust_process`] (the
    /// trust topic itself, which only the supervisor may speak on).
    pub const fn only(pid: u32) -> Self {
        let mut filter = Self::tree_of(pid);
        filter.root_only = true;
        filter
    }

    /// The tree of this process: itself and its children (the supervisor's view).
    pub fn this_process() -> Self {
        proc_ids(None).map_or_else(Self::any, |(pid, _)| Self::tree_of(pid))
    }

    /// The tree of this process's parent: the parent, its siblings and itself (a child's view).
    pub fn parent_tree() -> Self {
        proc_ids(None).map_or_else(Self::any, |(_, ppid)| Self::tree_of(ppid))
    }

    /// The root pid, if the filter has one.
    pub fn root(&self) -> Option<u32> {
        self.root
    }

    /// Trusts process `pid` as well, outside the tree (an external process the supervisor adopted), in place of
    /// the oldest process adopted before it if all slots are taken. Verdicts already given against it are
    /// forgotten.
    pub fn adopt(&mut self, pid: u32) {
        if pid == 0 || self.adopted.contains(&pid) {
            return;
        }
        self.adopted.rotate_right(1);
        self.adopted[0] = pid;
        self.forget_refusals();
    }

    fn forget_refusals(&mut self) {
        for slot in &mut self.cache {
            if slot.is_some_and(|(_, trusted)| !trusted) {
                *slot = None;
            }
        }
    }

    /// Whether samples of node `node_id`, created by process `pid`, are taken. The first sample of a node costs
    /// one read of `/proc/PID/stat`; later ones a lookup. A node whose process is gone and was never seen alive
    /// is not trusted.
    pub fn trusts(&mut self, node_id: u128, pid: u32) -> bool {
        let Some(root) = self.root else { return true };
        if self.root_only {
            return pid == root;
        }
        let generation = TRUSTED_HERE_GENERATION.load(Ordering::Acquire);
        if generation != self.generation {
            self.generation = generation;
            self.forget_refusals();
        }
        if let Some((_, trusted)) = self.cache.iter().flatten().find(|(id, _)| *id == node_id) {
            return *trusted;
        }
        let trusted = pid == root
            || (pid != 0 && self.adopted.contains(&pid))
            || trusted_here(pid)
            || proc_ids(Some(pid)).is_some_and(|(_, ppid)| ppid == root);
        self.cache[self.next] = Some((node_id, trusted));
        self.next = (self.next + 1) % CACHE_LEN;
        trusted
    }
}

/// (pid, parent pid) of process `pid` (`None`: this process), as `/proc` numbers them. Reads `/proc/PID/stat`
/// into a stack buffer: no allocation, so a receiver may call it in its cycle.
fn proc_ids(pid: Option<u32>) -> Option<(u32, u32)> {
    let mut path = [0u8; 32];
    let mut len = 0;
    let mut push = |bytes: &[u8]| {
        path[len..len + bytes.len()].copy_from_slice(bytes);
        len += bytes.len();
    };
    push(b"/proc/");
    match pid {
        Some(pid) => {
            let mut digits = [0u8; 10];
            let mut n = pid;
            let mut i = digits.len();
            loop {
                i -= 1;
                digits[i] = b'0' + (n % 10) as u8;
                n /= 10;
                if n == 0 {
                    break;
                }
            }
            push(&digits[i..]);
        }
        None => push(b"self"),
    }
    push(b"/stat\0");
    let mut buffer = [0u8; 512];
    // SAFETY: `path` is NUL-terminated; `buffer` is valid for writes of its length; the fd is closed once.
    let n = unsafe {
        let fd = libc::open(path.as_ptr().cast(), libc::O_RDONLY | libc::O_CLOEXEC);
        if fd < 0 {
            return None;
        }
        let n = libc::read(fd, buffer.as_mut_ptr().cast(), buffer.len());
        libc::close(fd);
        n
    };
    parse_stat(buffer.get(..usize::try_from(n).ok()?)?)
}

/// (pid, ppid) of a `/proc/PID/stat` line: `pid (comm) state ppid ...`. The command name may hold spaces and
/// parentheses, so the fields after it are found from its last `)`.
fn parse_stat(stat: &[u8]) -> Option<(u32, u32)> {
    let text = std::str::from_utf8(stat).ok()?;
    let (head, rest) = text.rsplit_once(')')?;
    let pid = head.split(' ').next()?.parse().ok()?;
    let mut fields = rest.split_ascii_whitespace();
    let _state = fields.next()?;
    let ppid = fields.next()?.parse().ok()?;
    Some((pid, ppid))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stat_lines_parse_whatever_the_command_name() {
        assert_eq!(parse_stat(b"123 (plant-proc) S 45 123 45 0 -1"), Some((123, 45)));
        assert_eq!(parse_stat(b"7 (a) b (c)) R 1 7 7"), Some((7, 1)));
        assert_eq!(parse_stat(b"garbage"), None);
        assert_eq!(parse_stat(b""), None);
    }

    #[test]
    fn this_process_and_its_parent_are_found() {
        let (pid, ppid) = proc_ids(None).expect("/proc/self/stat");
        assert_eq!(pid, std::process::id());
        assert_eq!(proc_ids(Some(pid)), Some((pid, ppid)));
        assert_eq!(proc_ids(Some(u32::MAX)), None);
    }

    #[test]
    fn a_tree_takes_its_root_and_children_only() {
        let me = std::process::id();
        let (_, parent) = proc_ids(None).unwrap();
        let mut mine = PublisherFilter::tree_of(me);
        assert!(mine.trusts(1, me), "the root");
        let mut child = std::process::Command::new("sleep").arg("5").spawn().unwrap();
        assert!(mine.trusts(2, child.id()), "a child");
        assert!(!mine.trusts(3, parent), "the root's parent");
        assert!(!mine.trusts(4, u32::MAX), "a process that does not exist");
        child.kill().unwrap();
        child.wait().unwrap();
        assert!(mine.trusts(2, child.id()), "a verdict is kept for the node");
        let mut parents = PublisherFilter::tree_of(parent);
        assert!(parents.trusts(5, me), "a child of the root");
        assert!(PublisherFilter::any().trusts(6, u32::MAX));
    }

    /// A process outside the tree is trusted once adopted, also after a sample of it was dropped; adopting more
    /// processes than there are slots forgets the oldest.
    #[test]
    fn an_adopted_process_is_trusted_outside_the_tree() {
        let (_, parent) = proc_ids(None).unwrap();
        let mut filter = PublisherFilter::tree_of(std::process::id());
        assert!(!filter.trusts(9, parent), "outside the tree");
        filter.adopt(parent);
        assert!(filter.trusts(9, parent), "adopted: the earlier verdict is forgotten");
        assert!(!filter.trusts(10, 0), "pid 0 is never adopted");
        for pid in [1_000_001, 1_000_002, 1_000_003, 1_000_004] {
            filter.adopt(pid);
        }
        assert!(!filter.trusts(11, parent), "the oldest adoption made room");
        assert!(filter.trusts(12, 1_000_004));
    }

    /// A pid named on the trust topic is trusted by every filter of the process that has a tree, also by one that
    /// dropped its samples before; a root-only filter takes the root alone. The pids are made up (no process has
    /// them), so that the other tests of this process, which share the list, are not affected.
    #[test]
    fn a_process_trusted_here_is_taken_by_every_tree_filter() {
        const EXTERNAL: u32 = 2_000_001;
        let me = std::process::id();
        let mut before = PublisherFilter::tree_of(me);
        assert!(!before.trusts(21, EXTERNAL), "not named yet");
        trust_process(EXTERNAL);
        trust_process(EXTERNAL);
        assert!(before.trusts(21, EXTERNAL), "named: the earlier verdict is forgotten");
        assert!(PublisherFilter::tree_of(me).trusts(22, EXTERNAL), "a filter made after");
        let mut only = PublisherFilter::only(me);
        assert!(only.trusts(23, me));
        assert!(!only.trusts(24, EXTERNAL), "a root-only filter ignores the named processes");
        let mut child = std::process::Command::new("sleep").arg("5").spawn().unwrap();
        assert!(!only.trusts(25, child.id()), "and the root's children");
        child.kill().unwrap();
        child.wait().unwrap();
        for pid in 2_000_100..2_000_100 + TRUSTED_HERE_LEN as u32 {
            trust_process(pid);
        }
        assert!(PublisherFilter::tree_of(me).trusts(26, 2_000_100 + TRUSTED_HERE_LEN as u32 - 1), "the newest");
        trust_process(0);
        assert!(!trusted_here(0), "pid 0 is never trusted");
    }

    #[test]
    fn the_cache_forgets_the_oldest_node_first() {
        let me = std::process::id();
        let mut filter = PublisherFilter::tree_of(me);
        for id in 0..CACHE_LEN as u128 + 1 {
            assert!(filter.trusts(id, me));
        }
        assert_eq!(filter.cache.iter().flatten().count(), CACHE_LEN);
        assert!(!filter.cache.iter().flatten().any(|(id, _)| *id == 0), "the oldest entry went first");
    }
}
