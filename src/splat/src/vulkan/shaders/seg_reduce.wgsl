// Segmentation kernel S1, per-Gaussian part: one thread per compact Gaussian sums its
// `seg_accumulate` records over its tiles. A Gaussian's intersections are listed at its
// contiguous emission slots `[goff[c], goff[c + 1])` in row-major tile order (`kk`: the sorted
// position of each, `slot_tile`: its tile), so each label's sum runs in tile order, as the CPU
// reference's stable sort-and-sum. The distinct labels are visited in ascending order (each
// tile's labels are sorted); zero records are skipped when finding labels. Output: at
// `out[out_off[c] ..]` `count[c]` pairs (label, bits of the weight sum), labels ascending.
#include "common/util.wgsl"

struct ReduceParams {
    n: u32,
    _p0: u32,
    _p1: u32,
    _p2: u32,
}

var<push_constant> pc: ReduceParams;

@group(0) @binding(0) var<storage, read> goff: array<u32>;
@group(0) @binding(1) var<storage, read> kk: array<u32>;
@group(0) @binding(2) var<storage, read> slot_tile: array<u32>;
@group(0) @binding(3) var<storage, read> ranges: array<u32>;
@group(0) @binding(4) var<storage, read> lab_off: array<u32>;
@group(0) @binding(5) var<storage, read> tile_labels: array<u32>;
@group(0) @binding(6) var<storage, read> tile_base: array<u32>;
@group(0) @binding(7) var<storage, read> rec: array<f32>;
@group(0) @binding(8) var<storage, read> out_off: array<u32>;
@group(0) @binding(9) var<storage, read_write> out: array<vec2<u32>>;
@group(0) @binding(10) var<storage, read_write> count: array<u32>;

const NONE: u32 = 0xffffffffu;

// Where intersection entry `e`'s records live: its tile's record base `b`, the tile's
// intersection count `nt`, the entry's index `j` in the tile, and the tile's label slots
// `lo .. lo + ns` (record of slot s: rec[b + s nt + j]).
struct EntryRef {
    b: u32,
    nt: u32,
    j: u32,
    lo: u32,
    ns: u32,
}

fn entry_ref(e: u32) -> EntryRef {
    let t = slot_tile[e];
    let st = ranges[2u * t];
    let lo = lab_off[t];
    return EntryRef(tile_base[t], ranges[2u * t + 1u] - st, kk[e] - st, lo, lab_off[t + 1u] - lo);
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let c = linear_group(wg, nwg) * 64u + li;
    if c >= pc.n {
        return;
    }
    let e0 = goff[c];
    let e1 = goff[c + 1u];
    let ob = out_off[c];
    var has_last = false;
    var last = 0u;
    var n_out = 0u;
    loop {
        // The smallest label above `last` with a nonzero record.
        var best = NONE;
        for (var e = e0; e < e1; e++) {
            let r = entry_ref(e);
            for (var s = 0u; s < r.ns; s++) {
                let l = tile_labels[r.lo + s];
                if l >= best {
                    break;
                }
                if has_last && l <= last {
                    continue;
                }
                if rec[r.b + s * r.nt + r.j] > 0.0 {
                    best = l;
                    break;
                }
            }
        }
        if best == NONE {
            break;
        }
        var sum = 0.0;
        for (var e = e0; e < e1; e++) {
            let r = entry_ref(e);
            for (var s = 0u; s < r.ns; s++) {
                let l = tile_labels[r.lo + s];
                if l == best {
                    sum += rec[r.b + s * r.nt + r.j];
                    break;
                }
                if l > best {
                    break;
                }
            }
        }
        out[ob + n_out] = vec2<u32>(best, bitcast<u32>(sum));
        n_out += 1u;
        has_last = true;
        last = best;
    }
    count[c] = n_out;
}
