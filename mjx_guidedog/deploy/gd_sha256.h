/* SHA-256 (FIPS 180-4) for checking the export's files against the digests in export.json. */
#ifndef GD_SHA256_H
#define GD_SHA256_H

#include <stddef.h>
#include <stdint.h>

typedef struct {
  uint32_t h[8];
  uint64_t bytes;
  unsigned char block[64];
  size_t fill;
} gd_sha256;

void gd_sha256_init(gd_sha256 *s);
void gd_sha256_update(gd_sha256 *s, const void *data, size_t n);
/* Writes 64 lowercase hex digits and a NUL into hex[65]. */
void gd_sha256_hex(gd_sha256 *s, char hex[65]);

#endif
