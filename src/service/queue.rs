//! A bounded queue that drops its OLDEST item when full, and counts the drops.
//!
//! This is the front end's input: when the front end falls behind, a stale frame is worth less
//! than the newest one, and the producer (ingest) must never wait. Built on a crossbeam
//! bounded channel: the sender keeps a receiver handle to evict with.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};

/// The producing end.
#[derive(Debug, Clone)]
pub struct DropOldestSender<T> {
    tx: Sender<T>,
    evict: Receiver<T>,
    dropped: Arc<AtomicU64>,
}

/// A queue of `capacity` (>= 1) items; the receiver is a plain crossbeam receiver.
pub fn drop_oldest<T>(capacity: usize) -> (DropOldestSender<T>, Receiver<T>) {
    let (tx, rx) = bounded(capacity.max(1));
    (
        DropOldestSender {
            tx,
            evict: rx.clone(),
            dropped: Arc::new(AtomicU64::new(0)),
        },
        rx,
    )
}

impl<T> DropOldestSender<T> {
    /// Queues `v`, evicting the oldest items while full. Never blocks.
    pub fn send(&self, mut v: T) {
        loop {
            match self.tx.try_send(v) {
                Ok(()) => return,
                Err(TrySendError::Full(back)) => {
                    v = back;
                    if self.evict.try_recv().is_ok() {
                        self.dropped.fetch_add(1, Ordering::Relaxed);
                    }
                }
                // Our own `evict` receiver keeps the channel connected.
                Err(TrySendError::Disconnected(_)) => return,
            }
        }
    }

    /// Items dropped so far.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// A shared handle on the drop counter.
    pub fn drop_counter(&self) -> Arc<AtomicU64> {
        self.dropped.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_newest_and_counts_drops() {
        let (tx, rx) = drop_oldest(3);
        for k in 0..10 {
            tx.send(k);
        }
        assert_eq!(tx.dropped(), 7);
        let got: Vec<i32> = rx.try_iter().collect();
        assert_eq!(got, vec![7, 8, 9]);
    }

    #[test]
    fn a_slow_consumer_never_blocks_the_producer() {
        let (tx, rx) = drop_oldest(2);
        let consumer = std::thread::spawn(move || {
            let mut seen = Vec::new();
            while let Ok(v) = rx.recv() {
                std::thread::sleep(std::time::Duration::from_millis(2));
                seen.push(v);
            }
            seen
        });
        let t = std::time::Instant::now();
        for k in 0..1000 {
            tx.send(k);
        }
        assert!(t.elapsed().as_millis() < 500, "the producer waited");
        let dropped = tx.dropped();
        drop(tx);
        let seen = consumer.join().unwrap();
        assert!(dropped > 0);
        assert_eq!(seen.len() as u64 + dropped, 1000);
        assert!(seen.windows(2).all(|w| w[0] < w[1]), "order kept");
        assert_eq!(*seen.last().unwrap(), 999, "the newest always arrives");
    }
}
