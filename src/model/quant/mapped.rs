//! A quantized tensor that borrows its blocks from the GGUF mapping, plugged into candle's
//! `QuantizedType` so that candle graphs (training of the memory module on the frozen
//! backbone) can use the mapped weights without a copy, through our kernels.

use std::ops::Range;
use std::sync::Arc;

use candle_core::quantized::{GgmlDType, QStorage, QTensor, QuantizedType};
use candle_core::{CpuStorage, Result, Shape, bail};
use half::f16;
use memmap2::Mmap;

use super::{ActBlock, BLOCK, Kernels, WeightType, dequantize_row, matmul, quantize_act};

/// `rows × cols` blocks of `ty` at `range` of the shared mapping.
#[derive(Clone)]
pub struct MappedBlocks {
    mmap: Arc<Mmap>,
    range: Range<usize>,
    ty: WeightType,
    cols: usize,
    kernels: Kernels,
}

impl MappedBlocks {
    /// `range` must hold whole rows of `cols` (a multiple of 32) weights of type `ty`.
    pub fn new(mmap: Arc<Mmap>, range: Range<usize>, ty: WeightType, cols: usize) -> Option<Self> {
        let row = ty.row_bytes(cols);
        let ok = cols.is_multiple_of(BLOCK)
            && cols > 0
            && range.end <= mmap.len()
            && range.start <= range.end
            && range.len().is_multiple_of(row);
        ok.then(|| Self {
            mmap,
            range,
            ty,
            cols,
            kernels: Kernels::detect(),
        })
    }

    /// A candle `QTensor` of shape (rows, cols) over these blocks.
    pub fn into_qtensor(self) -> Result<QTensor> {
        let shape = Shape::from((self.rows(), self.cols));
        QTensor::new(QStorage::Cpu(Box::new(self)), shape)
    }

    pub fn bytes(&self) -> &[u8] {
        &self.mmap[self.range.clone()]
    }

    pub fn rows(&self) -> usize {
        self.range.len() / self.ty.row_bytes(self.cols)
    }

    fn row(&self, r: usize) -> &[u8] {
        let rb = self.ty.row_bytes(self.cols);
        &self.bytes()[r * rb..(r + 1) * rb]
    }
}

impl QuantizedType for MappedBlocks {
    fn dtype(&self) -> GgmlDType {
        self.ty.ggml()
    }

    /// `dst (m × n) = lhs (m × k) · selfᵀ`, with the activations quantized to 8 bits.
    fn matmul_t(
        &self,
        (m, k, n): (usize, usize, usize),
        lhs: &[f32],
        dst: &mut [f32],
    ) -> Result<()> {
        if k != self.cols || n != self.rows() || lhs.len() != m * k || dst.len() < m * n {
            bail!(
                "mapped matmul: ({m}, {k}, {n}) does not fit a {}×{} weight",
                self.rows(),
                self.cols
            );
        }
        let mut act = vec![ActBlock::default(); m * k / BLOCK];
        quantize_act(lhs, &mut act);
        matmul(
            &self.kernels,
            self.ty,
            self.bytes(),
            (m, n, k),
            &act,
            &mut dst[..m * n],
        );
        Ok(())
    }

    fn matmul_t_f16(&self, mkn: (usize, usize, usize), lhs: &[f16], dst: &mut [f16]) -> Result<()> {
        let lhs: Vec<f32> = lhs.iter().map(|v| v.to_f32()).collect();
        let mut out = vec![0f32; mkn.0 * mkn.2];
        self.matmul_t(mkn, &lhs, &mut out)?;
        for (d, v) in dst.iter_mut().zip(&out) {
            *d = f16::from_f32(*v);
        }
        Ok(())
    }

    fn embedding(&self, ids: &[u32], rows: usize, hidden: usize) -> Result<CpuStorage> {
        if rows != self.rows() || hidden != self.cols {
            bail!(
                "mapped embedding: {rows}×{hidden} does not fit {}×{}",
                self.rows(),
                self.cols
            );
        }
        let mut out = vec![0f32; ids.len() * hidden];
        for (o, &id) in out.chunks_exact_mut(hidden).zip(ids) {
            if id as usize >= rows {
                bail!("token id {id} is outside the vocabulary of {rows}");
            }
            dequantize_row(self.ty, self.row(id as usize), o);
        }
        Ok(CpuStorage::F32(out))
    }

    fn dequantize(&self, elem_count: usize) -> Result<CpuStorage> {
        if elem_count != self.rows() * self.cols {
            bail!(
                "mapped dequantize: {elem_count} elements asked of {}",
                self.rows() * self.cols
            );
        }
        let mut out = vec![0f32; elem_count];
        let rb = self.ty.row_bytes(self.cols);
        for (o, row) in out
            .chunks_exact_mut(self.cols)
            .zip(self.bytes().chunks_exact(rb))
        {
            dequantize_row(self.ty, row, o);
        }
        Ok(CpuStorage::F32(out))
    }

    fn storage_size_in_bytes(&self) -> usize {
        self.range.len()
    }

    fn as_ptr(&self) -> *const u8 {
        self.bytes().as_ptr()
    }

    fn block_size(&self) -> usize {
        BLOCK
    }

    /// A mapped tensor is read-only: candle only re-quantizes tensors it allocated itself
    /// (`QTensor::quantize`), never one built over existing storage as this one is.
    fn from_float(&mut self, _xs: &[f32]) {
        unreachable!("a GGUF-mapped tensor is read-only")
    }

    fn from_float_imatrix(&mut self, _xs: &[f32], _w: &[f32], _n: usize) {
        unreachable!("a GGUF-mapped tensor is read-only")
    }

    fn size(&self) -> usize {
        self.range.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::quant::tests::{Lcg, random_row};
    use candle_core::quantized::QMatMul;
    use candle_core::{Device, Module, Tensor};
    use std::io::Write;

    /// A candle graph over mapped blocks gives the product of the dequantized weights
    /// (within the 8-bit activation error), and dequantize/embedding read the mapping.
    #[test]
    fn candle_qmatmul_over_mapped_blocks() {
        let (rows, cols) = (40, 64);
        let mut rng = Lcg(21);
        let bytes: Vec<u8> = (0..rows)
            .flat_map(|_| random_row(&mut rng, WeightType::Q4_1, cols))
            .collect();
        let mut file = tempfile::tempfile().unwrap();
        file.write_all(&[0u8; 32]).unwrap();
        file.write_all(&bytes).unwrap();
        // SAFETY: the temporary file is private to this test and not modified while mapped.
        let mmap = Arc::new(unsafe { Mmap::map(&file) }.unwrap());
        let blocks = MappedBlocks::new(mmap, 32..32 + bytes.len(), WeightType::Q4_1, cols).unwrap();
        assert_eq!(blocks.rows(), rows);
        let q = blocks.into_qtensor().unwrap();
        let w = q.dequantize(&Device::Cpu).unwrap();
        let x = Tensor::from_vec(
            (0..3 * cols)
                .map(|i| ((i * 7) % 11) as f32 / 5.0 - 1.0)
                .collect::<Vec<_>>(),
            (3, cols),
            &Device::Cpu,
        )
        .unwrap();
        let want = x.matmul(&w.t().unwrap()).unwrap();
        let got = QMatMul::from_qtensor(q).unwrap().forward(&x).unwrap();
        let diff: f32 = (got - &want)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar()
            .unwrap();
        let scale: f32 = want.abs().unwrap().max_all().unwrap().to_scalar().unwrap();
        assert!(diff <= 0.02 * scale, "diff {diff}, scale {scale}");
        // A range that is not whole rows is refused.
        // SAFETY: as above.
        let again = Arc::new(unsafe { Mmap::map(&file) }.unwrap());
        assert!(MappedBlocks::new(again, 0..7, WeightType::Q4_1, cols).is_none());
    }
}
