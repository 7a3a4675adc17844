//! Arrays larger than one storage-buffer binding may cover.

use std::ops::Range;

use crate::{Buffer, Context, VkError};

/// One logical array split into chunk buffers, each at most a byte limit
/// (`maxStorageBufferRange`: 128 MiB on lavapipe, 4 GiB on an H100), bound to a shader as a
/// descriptor array. Every chunk but the last holds exactly [`BigBuffer::chunk_elems`]
/// elements, so a shader finds element `i` at `chunks[i / chunk_elems][i % chunk_elems]`.
#[derive(Debug)]
pub struct BigBuffer {
    chunks: Vec<Buffer>,
    chunk_elems: u64,
    elem_bytes: u64,
    len: u64,
}

impl BigBuffer {
    /// Elements per chunk: the largest count whose bytes fit the limit, i.e. the chunk size
    /// is the largest multiple of the element size not above `limit_bytes`.
    ///
    /// # Panics
    /// If one element is larger than the limit.
    pub fn chunk_elems_for(elem_bytes: u64, limit_bytes: u64) -> u64 {
        assert!(
            elem_bytes > 0 && elem_bytes <= limit_bytes,
            "element of {elem_bytes} bytes does not fit a binding of {limit_bytes} bytes"
        );
        limit_bytes / elem_bytes
    }

    /// Element ranges of the chunks of an array of `len` elements.
    pub fn chunk_ranges(len: u64, chunk_elems: u64) -> Vec<Range<u64>> {
        (0..len.div_ceil(chunk_elems))
            .map(|c| c * chunk_elems..((c + 1) * chunk_elems).min(len))
            .collect()
    }

    /// Uploads `data`, split at the device's `maxStorageBufferRange`.
    pub fn upload<T: bytemuck::Pod>(ctx: &Context, data: &[T]) -> Result<BigBuffer, VkError> {
        Self::upload_with_limit(ctx, data, ctx.features().max_storage_buffer_range)
    }

    /// Uploads `data`, split into chunks of at most `limit_bytes` (tests use small limits).
    pub fn upload_with_limit<T: bytemuck::Pod>(
        ctx: &Context,
        data: &[T],
        limit_bytes: u64,
    ) -> Result<BigBuffer, VkError> {
        let elem_bytes = size_of::<T>() as u64;
        let limit = limit_bytes.min(ctx.features().max_storage_buffer_range);
        let chunk_elems = Self::chunk_elems_for(elem_bytes, limit);
        let mut ranges = Self::chunk_ranges(data.len() as u64, chunk_elems);
        if ranges.is_empty() {
            ranges.push(0..0); // one (empty) chunk so there is always something to bind
        }
        let chunks = ranges
            .into_iter()
            .map(|r| ctx.upload(&data[r.start as usize..r.end as usize]))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(BigBuffer {
            chunks,
            chunk_elems,
            elem_bytes,
            len: data.len() as u64,
        })
    }

    /// The chunk buffers, in order.
    pub fn chunks(&self) -> &[Buffer] {
        &self.chunks
    }

    /// Elements per full chunk.
    pub fn chunk_elems(&self) -> u64 {
        self.chunk_elems
    }

    /// Total elements.
    pub fn len(&self) -> u64 {
        self.len
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Size of one element in bytes.
    pub fn elem_bytes(&self) -> u64 {
        self.elem_bytes
    }

    /// Buffers for a descriptor array of `slots` entries: the chunks, then the last chunk
    /// repeated to fill the slots the shader declares (it never indexes them).
    ///
    /// # Panics
    /// If there are more chunks than slots.
    pub fn bindings(&self, slots: usize) -> Vec<&Buffer> {
        assert!(
            self.chunks.len() <= slots,
            "{} chunks do not fit a descriptor array of {slots}",
            self.chunks.len()
        );
        let last = self.chunks.last().unwrap();
        self.chunks
            .iter()
            .chain(std::iter::repeat(last))
            .take(slots)
            .collect()
    }

    /// Downloads all chunks into one vector.
    pub fn download<T: bytemuck::Pod>(&self, ctx: &Context) -> Result<Vec<T>, VkError> {
        assert_eq!(
            size_of::<T>() as u64,
            self.elem_bytes,
            "element type changed"
        );
        let mut out = Vec::with_capacity(self.len as usize);
        for c in &self.chunks {
            out.extend(ctx.download::<T>(c)?);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunk_size_is_largest_multiple_of_element_not_above_limit() {
        assert_eq!(BigBuffer::chunk_elems_for(4, 128 << 20), 32 << 20);
        assert_eq!(BigBuffer::chunk_elems_for(12, 100), 8); // 96 bytes
        assert_eq!(BigBuffer::chunk_elems_for(32, 32), 1);
        assert_eq!(
            BigBuffer::chunk_elems_for(16, (4u64 << 30) - 1),
            268_435_455
        );
    }

    #[test]
    #[should_panic]
    fn element_larger_than_limit_panics() {
        BigBuffer::chunk_elems_for(64, 32);
    }

    #[test]
    fn chunk_ranges_cover_exactly() {
        assert!(BigBuffer::chunk_ranges(0, 8).is_empty());
        assert_eq!(BigBuffer::chunk_ranges(8, 8), vec![0..8]);
        assert_eq!(BigBuffer::chunk_ranges(17, 8), vec![0..8, 8..16, 16..17]);
        for len in [1u64, 7, 8, 9, 1000, 1001] {
            let r = BigBuffer::chunk_ranges(len, 7);
            assert_eq!(r.first().unwrap().start, 0);
            assert_eq!(r.last().unwrap().end, len);
            assert!(r.windows(2).all(|w| w[0].end == w[1].start));
            assert!(r.iter().all(|c| c.end - c.start <= 7 && c.end > c.start));
        }
    }
}
