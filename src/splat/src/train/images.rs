//! Training images loaded on demand and kept in a least-recently-used cache with a byte budget,
//! so that a night at full resolution (36 x 35 MB of 8-bit RGB) never needs every image in RAM.
//!
//! Images are held decoded as 8-bit RGB (3 bytes per pixel) and converted to `f32` per use.
//! After each load the least recently used images are dropped until the cache fits its budget;
//! the image just loaded is always kept, so a budget smaller than one image still works (each
//! use decodes again). The held bytes exceed the budget only between a load and the evictions
//! it causes ([`ImageCache::peak_bytes`] counts that moment).

use std::sync::Arc;

use image::RgbImage;

use wheat3dgs_core::store::dataset::Dataset;
use wheat3dgs_core::store::StoreError;

/// LRU cache of decoded view images, keyed by index into [`Dataset::views`].
#[derive(Debug)]
pub struct ImageCache {
    budget: u64,
    /// Per view: the image and the tick of its last use.
    slots: Vec<Option<(Arc<RgbImage>, u64)>>,
    used: u64,
    tick: u64,
    pub hits: u64,
    pub misses: u64,
    pub peak_bytes: u64,
}

impl ImageCache {
    /// An empty cache for `n_views` views and a budget of `budget_bytes`.
    pub fn new(n_views: usize, budget_bytes: u64) -> Self {
        Self {
            budget: budget_bytes,
            slots: vec![None; n_views],
            used: 0,
            tick: 0,
            hits: 0,
            misses: 0,
            peak_bytes: 0,
        }
    }

    pub fn budget_bytes(&self) -> u64 {
        self.budget
    }

    /// Bytes of decoded images held now.
    pub fn used_bytes(&self) -> u64 {
        self.used
    }

    /// Number of images held now.
    pub fn len(&self) -> usize {
        self.slots.iter().filter(|s| s.is_some()).count()
    }

    pub fn is_empty(&self) -> bool {
        self.used == 0 && self.len() == 0
    }

    /// The image of view `view` (an index into `ds.views`), loading it on a miss.
    pub fn get(&mut self, ds: &Dataset, view: usize) -> Result<Arc<RgbImage>, StoreError> {
        self.get_with(view, || {
            let name = ds
                .views
                .get(view)
                .map(|v| v.name.as_str())
                .ok_or_else(|| StoreError::invalid(&ds.root, format!("no view number {view}")))?;
            ds.load_image(name)
        })
    }

    /// Like [`Self::get`] with the loader given (what `get` uses; tests use it directly).
    pub fn get_with(
        &mut self,
        view: usize,
        load: impl FnOnce() -> Result<RgbImage, StoreError>,
    ) -> Result<Arc<RgbImage>, StoreError> {
        self.tick += 1;
        if let Some((img, last)) = self.slots.get_mut(view).and_then(|s| s.as_mut()) {
            *last = self.tick;
            self.hits += 1;
            return Ok(img.clone());
        }
        if view >= self.slots.len() {
            self.slots.resize(view + 1, None);
        }
        self.misses += 1;
        let img = Arc::new(load()?);
        self.used += img.as_raw().len() as u64;
        self.slots[view] = Some((img.clone(), self.tick));
        self.peak_bytes = self.peak_bytes.max(self.used);
        while self.used > self.budget {
            let oldest = self
                .slots
                .iter()
                .enumerate()
                .filter_map(|(i, s)| s.as_ref().map(|(_, t)| (*t, i)))
                .filter(|&(_, i)| i != view)
                .min();
            let Some((_, i)) = oldest else { break };
            if let Some((old, _)) = self.slots[i].take() {
                self.used -= old.as_raw().len() as u64;
            }
        }
        Ok(img)
    }
}

/// An 8-bit image as the renderer's `f32` RGB layout, values `v / 255`.
pub fn to_f32(img: &RgbImage) -> Vec<f32> {
    img.as_raw().iter().map(|&b| b as f32 / 255.0).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img(v: u8) -> RgbImage {
        RgbImage::from_pixel(10, 10, image::Rgb([v, v, v]))
    }

    #[test]
    fn least_recently_used_images_leave_first_and_the_budget_holds() {
        // 300 bytes per image, budget 700: at most two held.
        let mut c = ImageCache::new(4, 700);
        let mut loads = vec![];
        let get = |c: &mut ImageCache, v: usize, loads: &mut Vec<usize>| {
            c.get_with(v, || {
                loads.push(v);
                Ok(img(v as u8))
            })
            .unwrap()
        };
        get(&mut c, 0, &mut loads);
        get(&mut c, 1, &mut loads);
        get(&mut c, 0, &mut loads); // hit; 1 is now the oldest
        get(&mut c, 2, &mut loads); // evicts 1
        assert_eq!(c.len(), 2);
        assert!(c.used_bytes() <= 700);
        let again = get(&mut c, 0, &mut loads); // still there
        assert_eq!(again.get_pixel(0, 0).0, [0, 0, 0]);
        get(&mut c, 1, &mut loads); // reloaded, evicts 2
        assert_eq!(loads, [0, 1, 2, 1]);
        assert_eq!((c.hits, c.misses), (2, 4));
        assert_eq!(c.peak_bytes, 900);
    }

    #[test]
    fn a_budget_below_one_image_keeps_only_the_last() {
        let mut c = ImageCache::new(3, 10);
        for v in 0..3 {
            c.get_with(v, || Ok(img(v as u8))).unwrap();
            assert_eq!(c.len(), 1);
        }
        assert_eq!(c.used_bytes(), 300);
    }

    #[test]
    fn load_errors_pass_through_and_cache_nothing() {
        let mut c = ImageCache::new(1, 1000);
        let e = c.get_with(0, || Err(StoreError::invalid("x.png", "broken"))).unwrap_err();
        assert_eq!(e.to_string(), "x.png: broken");
        assert!(c.is_empty());
    }

    #[test]
    fn conversion_scales_to_unit_range() {
        let v = to_f32(&img(255));
        assert_eq!(v.len(), 300);
        assert!(v.iter().all(|&x| x == 1.0));
    }
}
