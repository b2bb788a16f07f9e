//! The latest-frame slot between the receiving thread and the workers: one waiting frame at
//! most; a newer frame replaces it (the caller counts the drop), so a slow pipeline never
//! builds a queue and always works on the freshest frame.

use std::sync::{Condvar, Mutex};

/// A slot of one.
#[derive(Debug, Default)]
pub struct LatestSlot<T> {
    state: Mutex<(Option<T>, bool)>,
    ready: Condvar,
}

impl<T> LatestSlot<T> {
    /// An empty, open slot.
    pub fn new() -> Self {
        Self { state: Mutex::new((None, false)), ready: Condvar::new() }
    }

    /// Puts `item`, returning the waiting item it replaced (a drop). After [`close`](Self::close)
    /// the item itself is returned.
    pub fn put(&self, item: T) -> Option<T> {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        if s.1 {
            return Some(item);
        }
        let old = s.0.replace(item);
        self.ready.notify_one();
        old
    }

    /// Waits for an item; `None` once the slot is closed.
    pub fn take(&self) -> Option<T> {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            if s.1 {
                return None;
            }
            if let Some(item) = s.0.take() {
                return Some(item);
            }
            s = self.ready.wait(s).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// Closes the slot: waiting workers wake with `None`; returns the frame left waiting.
    pub fn close(&self) -> Option<T> {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        s.1 = true;
        self.ready.notify_all();
        s.0.take()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn newest_wins_and_close_wakes() {
        let s = std::sync::Arc::new(LatestSlot::new());
        assert_eq!(s.put(1), None);
        assert_eq!(s.put(2), Some(1));
        assert_eq!(s.take(), Some(2));
        let s2 = s.clone();
        let h = std::thread::spawn(move || s2.take());
        std::thread::sleep(std::time::Duration::from_millis(50));
        assert_eq!(s.close(), None);
        assert_eq!(h.join().unwrap(), None);
        assert_eq!(s.put(3), Some(3));
    }
}
