/* The integer half of keyed_normal (dgtorch/noise.py): for each key and each of `pairs`
 * Box-Muller pairs, the uniforms u = (splitmix64(key * (2 pairs + 1) + lane) >> 11) 2^-53
 * of lanes 2p and 2p + 1, given as 1 - u of the first (in (0, 1], for the radius) and
 * two_pi * u of the second (the angle). Integer arithmetic wraps as torch's int64 does,
 * and both float results are exact or one rounded product, so they equal the torch
 * path's bit for bit; the logarithm, square root and trigonometry stay in torch.
 * Build with -ffp-contract=off. */

#include <stdint.h>

#include "hash.h"

void keyed_box_muller_inputs(int64_t n, int64_t pairs, const int64_t *keys, double two_pi,
                             double *one_minus_u, double *angle) {
    uint64_t lanes = (uint64_t)(2 * pairs + 1);
    for (int64_t i = 0; i < n; i++) {
        uint64_t base = (uint64_t)keys[i] * lanes;
        for (int64_t p = 0; p < pairs; p++) {
            uint64_t a = mix64(base + (uint64_t)(2 * p) + SPLITMIX_GOLDEN) >> 11;
            uint64_t b = mix64(base + (uint64_t)(2 * p + 1) + SPLITMIX_GOLDEN) >> 11;
            one_minus_u[i * pairs + p] = 1.0 - (double)a * (1.0 / 9007199254740992.0);
            angle[i * pairs + p] = two_pi * ((double)b * (1.0 / 9007199254740992.0));
        }
    }
}
