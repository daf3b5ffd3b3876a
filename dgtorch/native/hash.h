/* The splitmix64 finaliser, shared by the sample table (adaptive.h) and the keyed noise
 * (noise.c); dgtorch/noise.py computes the same function with torch's int64 ops. */
#ifndef DGTORCH_HASH_H
#define DGTORCH_HASH_H

#include <stdint.h>

static inline uint64_t mix64(uint64_t z) {
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
    return z ^ (z >> 31);
}

#define SPLITMIX_GOLDEN 0x9e3779b97f4a7c15ULL

#endif
