//! A latest-value slot shared between threads: writers replace the value, readers see only the
//! newest one, and a reader can sleep until something newer than what it last saw arrives.
//! Like `tokio::sync::watch`, but with a blocking, deadline-bounded wait for the control loop's
//! plain thread. Memory stays one value however fast the writer goes.

use std::sync::{Condvar, Mutex};
use std::time::Instant;

/// The newest value and its version (incremented on every update).
#[derive(Debug, Default)]
pub struct LatestSlot<T> {
    inner: Mutex<(T, u64)>,
    changed: Condvar,
}

impl<T: Clone> LatestSlot<T> {
    /// A slot holding `value` at version 0.
    pub fn new(value: T) -> Self {
        LatestSlot {
            inner: Mutex::new((value, 0)),
            changed: Condvar::new(),
        }
    }

    /// Changes the value in place and wakes every waiter.
    pub fn update(&self, change: impl FnOnce(&mut T)) {
        let mut guard = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        change(&mut guard.0);
        guard.1 += 1;
        drop(guard);
        self.changed.notify_all();
    }

    /// A copy of the newest value and its version.
    pub fn get(&self) -> (T, u64) {
        let guard = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        (guard.0.clone(), guard.1)
    }

    /// The current version.
    pub fn version(&self) -> u64 {
        self.inner.lock().unwrap_or_else(|e| e.into_inner()).1
    }

    /// Sleeps until the version differs from `seen` or `deadline` passes; returns whether it
    /// changed.
    pub fn wait_for_change(&self, seen: u64, deadline: Instant) -> bool {
        let mut guard = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        while guard.1 == seen {
            let now = Instant::now();
            if now >= deadline {
                return false;
            }
            guard = self
                .changed
                .wait_timeout(guard, deadline - now)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use std::time::Duration;

    #[test]
    fn readers_see_only_the_newest_value_and_wake_on_change() {
        let slot = Arc::new(LatestSlot::new(0u32));
        let seen = slot.version();
        assert!(!slot.wait_for_change(seen, Instant::now() + Duration::from_millis(5)));
        let writer = {
            let slot = slot.clone();
            std::thread::spawn(move || {
                for i in 1..=1000 {
                    slot.update(|v| *v = i);
                }
            })
        };
        assert!(slot.wait_for_change(seen, Instant::now() + Duration::from_secs(5)));
        writer.join().unwrap();
        assert_eq!(slot.get(), (1000, 1000));
    }
}
