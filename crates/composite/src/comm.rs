//! The communicator abstraction: one code path for one process and for MPI.

/// The collectives the compositor needs. Every rank must make the same calls in the same order.
///
/// Byte counts are per rank, in rank order; block `i` of a send or receive buffer starts where
/// block `i − 1` ends (displacements are the prefix sums of the counts). Implementations may
/// limit a buffer to `i32::MAX` bytes (MPI counts are `int`); the compositor checks that before
/// calling, on all ranks alike.
pub trait Comm {
    /// This process's rank, `0..size()`.
    fn rank(&self) -> usize;
    /// Number of ranks.
    fn size(&self) -> usize;
    /// Maximum of `v` over all ranks (`MPI_Allreduce` with `MPI_MAX`).
    fn all_reduce_max_u32(&self, v: u32) -> u32;
    /// Sends `send` block `i` (`send_counts[i]` bytes) to rank `i` and receives rank `i`'s block
    /// for this rank into `recv` block `i` (`recv_counts[i]` bytes) (`MPI_Alltoallv`).
    fn all_to_all_v(
        &self,
        send: &[u8],
        send_counts: &[usize],
        recv: &mut [u8],
        recv_counts: &[usize],
    );
    /// Gathers every rank's `send` on rank 0 (`MPI_Gatherv`): rank 0 passes
    /// `Some((buffer, counts))`, the others `None`.
    fn gather_v(&self, send: &[u8], recv: Option<(&mut [u8], &[usize])>);
    /// Stops all ranks, printing `msg` (`MPI_Abort`). Used when one rank fails where the
    /// others cannot learn of it, so that nobody waits forever in a collective.
    fn abort(&self, msg: &str) -> !;
    /// The largest buffer one collective may carry, in bytes.
    fn max_message_bytes(&self) -> usize {
        usize::MAX
    }
    /// Rank 0's `data` on every rank; the other ranks' `data` is ignored. `MpiComm` makes it
    /// two `MPI_Bcast`s (length, bytes); this default, for other communicators, is built on
    /// [`Comm::all_reduce_max_u32`] (the length) and [`Comm::all_to_all_v`] (rank 0 sends its
    /// block to every rank), with payloads limited to `u32::MAX` bytes.
    fn broadcast(&self, data: &[u8]) -> Vec<u8> {
        let (rank, size) = (self.rank(), self.size());
        if size <= 1 {
            return data.to_vec();
        }
        let mine = if rank == 0 {
            u32::try_from(data.len()).expect("a broadcast carries at most u32::MAX bytes")
        } else {
            0
        };
        let n = self.all_reduce_max_u32(mine) as usize;
        let mut send_counts = vec![0usize; size];
        let mut recv_counts = vec![0usize; size];
        if rank == 0 {
            send_counts.fill(n);
        }
        recv_counts[0] = n;
        let send: Vec<u8> = if rank == 0 {
            (0..size).flat_map(|_| data.iter().copied()).collect()
        } else {
            Vec::new()
        };
        let mut recv = vec![0u8; n];
        self.all_to_all_v(&send, &send_counts, &mut recv, &recv_counts);
        recv
    }
}

/// The one-process communicator (size 1). [`Comm::abort`] panics with the message.
#[derive(Clone, Copy, Debug, Default)]
pub struct LocalComm;

impl Comm for LocalComm {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        1
    }
    fn all_reduce_max_u32(&self, v: u32) -> u32 {
        v
    }
    fn all_to_all_v(
        &self,
        send: &[u8],
        send_counts: &[usize],
        recv: &mut [u8],
        recv_counts: &[usize],
    ) {
        assert_eq!((send_counts.len(), recv_counts.len()), (1, 1));
        assert_eq!(send_counts[0], recv_counts[0]);
        recv[..recv_counts[0]].copy_from_slice(&send[..send_counts[0]]);
    }
    fn gather_v(&self, send: &[u8], recv: Option<(&mut [u8], &[usize])>) {
        let (buf, counts) = recv.expect("rank 0 passes a receive buffer");
        assert_eq!(counts, [send.len()]);
        buf[..send.len()].copy_from_slice(send);
    }
    fn abort(&self, msg: &str) -> ! {
        panic!("composite aborted: {msg}")
    }
}

#[cfg(feature = "mpi")]
pub use mpi_impl::MpiComm;

#[cfg(feature = "mpi")]
mod mpi_impl {
    use super::Comm;
    use mpi::collective::SystemOperation;
    use mpi::datatype::{Partition, PartitionMut};
    use mpi::environment::Universe;
    use mpi::topology::{Communicator, SimpleCommunicator};
    use mpi::traits::*;

    /// [`Comm`] over MPI's world communicator (feature `mpi`, through rsmpi).
    ///
    /// Made by [`MpiComm::init`], it owns the MPI environment and finalizes it when dropped;
    /// [`MpiComm::from_world`] wraps a communicator whose environment the caller owns.
    pub struct MpiComm {
        world: SimpleCommunicator,
        _universe: Option<Universe>,
    }

    /// Displacements (prefix sums) of `counts`, as MPI `int`s, or `None` if any count or offset
    /// exceeds `i32::MAX`.
    fn mpi_counts(counts: &[usize]) -> Option<(Vec<i32>, Vec<i32>)> {
        let mut c = Vec::with_capacity(counts.len());
        let mut d = Vec::with_capacity(counts.len());
        let mut at = 0usize;
        for &n in counts {
            d.push(i32::try_from(at).ok()?);
            c.push(i32::try_from(n).ok()?);
            at = at.checked_add(n)?;
        }
        i32::try_from(at).ok()?;
        Some((c, d))
    }

    impl MpiComm {
        /// Initializes MPI and takes the world communicator; `None` if MPI was already
        /// initialized (then use [`MpiComm::from_world`]).
        pub fn init() -> Option<Self> {
            let universe = mpi::initialize()?;
            Some(Self {
                world: universe.world(),
                _universe: Some(universe),
            })
        }

        /// Wraps `world`; the caller keeps the `Universe` alive for as long as this is used.
        pub fn from_world(world: SimpleCommunicator) -> Self {
            Self {
                world,
                _universe: None,
            }
        }

        /// The wrapped communicator.
        pub fn world(&self) -> &SimpleCommunicator {
            &self.world
        }

        fn counts(&self, what: &str, counts: &[usize]) -> (Vec<i32>, Vec<i32>) {
            mpi_counts(counts).unwrap_or_else(|| {
                self.abort(&format!(
                    "{what}: a buffer over i32::MAX bytes reached MpiComm (the compositor should have refused it)"
                ))
            })
        }
    }

    /// An empty slice's pointer is dangling, and `[u8]`'s dangling pointer is `0x1`, which is
    /// Open MPI's `MPI_IN_PLACE`: an empty send buffer would turn the call into an in-place one
    /// (seen as heap corruption in `MPI_Alltoallv` on ranks with no fragments). Empty buffers
    /// are therefore replaced by an empty slice of a real one-byte array.
    fn real_ptr<'a>(b: &'a [u8], dummy: &'a [u8; 1]) -> &'a [u8] {
        if b.is_empty() {
            &dummy[..0]
        } else {
            b
        }
    }

    fn real_ptr_mut<'a>(b: &'a mut [u8], dummy: &'a mut [u8; 1]) -> &'a mut [u8] {
        if b.is_empty() {
            &mut dummy[..0]
        } else {
            b
        }
    }

    impl Comm for MpiComm {
        fn rank(&self) -> usize {
            self.world.rank() as usize
        }
        fn size(&self) -> usize {
            self.world.size() as usize
        }
        fn all_reduce_max_u32(&self, v: u32) -> u32 {
            let mut out = 0u32;
            self.world
                .all_reduce_into(&v, &mut out, SystemOperation::max());
            out
        }
        fn all_to_all_v(
            &self,
            send: &[u8],
            send_counts: &[usize],
            recv: &mut [u8],
            recv_counts: &[usize],
        ) {
            assert_eq!(send_counts.len(), self.size());
            assert_eq!(recv_counts.len(), self.size());
            let (sc, sd) = self.counts("all_to_all_v send", send_counts);
            let (rc, rd) = self.counts("all_to_all_v receive", recv_counts);
            let (mut d0, d1) = ([0u8; 1], [0u8; 1]);
            let send = real_ptr(send, &d1);
            let recv = real_ptr_mut(recv, &mut d0);
            let s = Partition::new(send, sc, sd);
            let mut r = PartitionMut::new(recv, rc, rd);
            self.world.all_to_all_varcount_into(&s, &mut r);
        }
        fn gather_v(&self, send: &[u8], recv: Option<(&mut [u8], &[usize])>) {
            let root = self.world.process_at_rank(0);
            let d1 = [0u8; 1];
            let send = real_ptr(send, &d1);
            match recv {
                Some((buf, counts)) => {
                    assert_eq!(self.rank(), 0, "only rank 0 receives");
                    let (c, d) = self.counts("gather_v", counts);
                    let mut d0 = [0u8; 1];
                    let mut r = PartitionMut::new(real_ptr_mut(buf, &mut d0), c, d);
                    root.gather_varcount_into_root(send, &mut r);
                }
                None => root.gather_varcount_into(send),
            }
        }
        fn broadcast(&self, data: &[u8]) -> Vec<u8> {
            // Two MPI_Bcasts from rank 0: the length, then the bytes.
            let root = self.world.process_at_rank(0);
            let mut n = if self.rank() == 0 {
                u64::try_from(data.len()).expect("usize fits u64")
            } else {
                0
            };
            root.broadcast_into(&mut n);
            if n > self.max_message_bytes() as u64 {
                self.abort(&format!(
                    "broadcast of {n} bytes exceeds MPI's {} per message",
                    self.max_message_bytes()
                ));
            }
            let mut buf = if self.rank() == 0 {
                data.to_vec()
            } else {
                vec![0u8; n as usize]
            };
            if n > 0 {
                root.broadcast_into(&mut buf[..]);
            }
            buf
        }
        fn abort(&self, msg: &str) -> ! {
            eprintln!("shellmarch-composite: rank {}: {msg}", self.rank());
            self.world.abort(1)
        }
        fn max_message_bytes(&self) -> usize {
            i32::MAX as usize
        }
    }
}
