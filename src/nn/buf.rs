//! A growable scratch buffer whose data starts on a 64-byte (cache line)
//! boundary, so padded feature-major rows never straddle lines.

use super::real::Real;

const ALIGN: usize = 64;

/// Zero-initialised scratch that only reallocates when asked for more than
/// it ever held (so a warmed-up workspace never allocates).
#[derive(Clone, Debug, Default)]
pub(crate) struct AlignedBuf<T: Real> {
    data: Vec<T>,
    off: usize,
    len: usize,
}

impl<T: Real> AlignedBuf<T> {
    /// Makes `len` elements available (new elements are zero; kept ones keep
    /// their values).
    pub(crate) fn ensure(&mut self, len: usize) {
        if self.off + len > self.data.len() {
            let slack = ALIGN / std::mem::size_of::<T>();
            let mut data = vec![T::ZERO; len + slack];
            let off = data.as_ptr().align_offset(ALIGN).min(slack);
            let keep = self.len.min(len);
            data[off..off + keep].copy_from_slice(&self.data[self.off..self.off + keep]);
            self.data = std::mem::take(&mut data);
            self.off = off;
        }
        self.len = len;
    }

    pub(crate) fn as_slice(&self) -> &[T] {
        &self.data[self.off..self.off + self.len]
    }

    pub(crate) fn as_mut_slice(&mut self) -> &mut [T] {
        &mut self.data[self.off..self.off + self.len]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aligned_and_growing_keeps_values() {
        let mut b = AlignedBuf::<f32>::default();
        b.ensure(10);
        assert_eq!(b.as_slice().as_ptr() as usize % ALIGN, 0);
        b.as_mut_slice()[3] = 5.0;
        b.ensure(1000);
        assert_eq!(b.as_slice().as_ptr() as usize % ALIGN, 0);
        assert_eq!(b.as_slice()[3], 5.0);
        assert_eq!(b.as_slice()[999], 0.0);
        let p = b.as_slice().as_ptr();
        b.ensure(20);
        b.ensure(1000);
        assert_eq!(p, b.as_slice().as_ptr(), "no reallocation within capacity");
    }
}
