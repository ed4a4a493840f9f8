// Workgroup-wide exclusive scan of one u32 per invocation over 256 invocations, ordered by
// `tid = subgroup_id * subgroup_size + subgroup_invocation_id` (callers assign their items by
// this `tid`, so the order never depends on how the device maps invocations to subgroups).
// Needs at most 32 subgroups (subgroup size >= 8, checked at device selection).

var<workgroup> wg_sg_totals: array<u32, 32>;

// Returns (exclusive prefix, workgroup total). Must be reached by every invocation.
fn wg_exclusive_scan(v: u32, sg_id: u32, sg_lane: u32, sg_size: u32, num_sg: u32) -> vec2<u32> {
    let incl = subgroupInclusiveAdd(v);
    if sg_lane == sg_size - 1u {
        wg_sg_totals[sg_id] = incl;
    }
    workgroupBarrier();
    var pre = 0u;
    var tot = 0u;
    for (var k = 0u; k < num_sg; k++) {
        let s = wg_sg_totals[k];
        if k < sg_id {
            pre += s;
        }
        tot += s;
    }
    workgroupBarrier();
    return vec2<u32>(incl - v + pre, tot);
}
