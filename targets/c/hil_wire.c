/* hil_wire.c: CRC-32, SHA-256, HMAC-SHA256 and the frame codec of docs/protocol.md, C99 with
 * libc only. Every field is written and read little-endian at its offset with explicit byte
 * shifts, never by casting a buffer, so it is correct on any host and any alignment. The
 * decoder makes the checks of hil.protocol.wire.decode in the same order and gives the same reasons
 * (tests/test_c_target.py compares the two on generated corpora). */
#include "hil_wire.h"

#include <math.h>
#include <string.h>

const char *hil_reason(int result)
{
    static const char *const names[] = {"ok", "size", "magic", "version", "type", "crc",
                                        "flags", "auth", "session", "value", "config"};
    if (result < 0 || result > HIL_ERR_CONFIG)
        return "unknown";
    return names[result];
}

/* --- little-endian fields ------------------------------------------------------------- */

static void put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }

static void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

static void put_u64(uint8_t *p, uint64_t v)
{
    put_u32(p, (uint32_t)v);
    put_u32(p + 4, (uint32_t)(v >> 32));
}

static void put_i64(uint8_t *p, int64_t v) { put_u64(p, (uint64_t)v); }

/* IEEE 754 binary64: the same bits as a uint64, in the integers' byte order on every host
 * this code targets. */
static void put_f64(uint8_t *p, double v)
{
    uint64_t bits;
    memcpy(&bits, &v, sizeof bits);
    put_u64(p, bits);
}

static uint16_t get_u16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }

static uint32_t get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16)
           | ((uint32_t)p[3] << 24);
}

static uint64_t get_u64(const uint8_t *p)
{
    return (uint64_t)get_u32(p) | ((uint64_t)get_u32(p + 4) << 32);
}

static int64_t get_i64(const uint8_t *p)
{
    uint64_t u = get_u64(p);
    int64_t v;
    memcpy(&v, &u, sizeof v);  /* two's complement without an implementation-defined cast */
    return v;
}

static double get_f64(const uint8_t *p)
{
    uint64_t bits = get_u64(p);
    double v;
    memcpy(&v, &bits, sizeof v);
    return v;
}

/* Offsets come from the generated structs: they are the wire offsets. */
#define OFF(type, field) offsetof(type, field)

/* --- CRC-32 ----------------------------------------------------------------------------- */

static const uint32_t crc_table[256] = {
    0x00000000u, 0x77073096u, 0xee0e612cu, 0x990951bau, 0x076dc419u, 0x706af48fu,
    0xe963a535u, 0x9e6495a3u, 0x0edb8832u, 0x79dcb8a4u, 0xe0d5e91eu, 0x97d2d988u,
    0x09b64c2bu, 0x7eb17cbdu, 0xe7b82d07u, 0x90bf1d91u, 0x1db71064u, 0x6ab020f2u,
    0xf3b97148u, 0x84be41deu, 0x1adad47du, 0x6ddde4ebu, 0xf4d4b551u, 0x83d385c7u,
    0x136c9856u, 0x646ba8c0u, 0xfd62f97au, 0x8a65c9ecu, 0x14015c4fu, 0x63066cd9u,
    0xfa0f3d63u, 0x8d080df5u, 0x3b6e20c8u, 0x4c69105eu, 0xd56041e4u, 0xa2677172u,
    0x3c03e4d1u, 0x4b04d447u, 0xd20d85fdu, 0xa50ab56bu, 0x35b5a8fau, 0x42b2986cu,
    0xdbbbc9d6u, 0xacbcf940u, 0x32d86ce3u, 0x45df5c75u, 0xdcd60dcfu, 0xabd13d59u,
    0x26d930acu, 0x51de003au, 0xc8d75180u, 0xbfd06116u, 0x21b4f4b5u, 0x56b3c423u,
    0xcfba9599u, 0xb8bda50fu, 0x2802b89eu, 0x5f058808u, 0xc60cd9b2u, 0xb10be924u,
    0x2f6f7c87u, 0x58684c11u, 0xc1611dabu, 0xb6662d3du, 0x76dc4190u, 0x01db7106u,
    0x98d220bcu, 0xefd5102au, 0x71b18589u, 0x06b6b51fu, 0x9fbfe4a5u, 0xe8b8d433u,
    0x7807c9a2u, 0x0f00f934u, 0x9609a88eu, 0xe10e9818u, 0x7f6a0dbbu, 0x086d3d2du,
    0x91646c97u, 0xe6635c01u, 0x6b6b51f4u, 0x1c6c6162u, 0x856530d8u, 0xf262004eu,
    0x6c0695edu, 0x1b01a57bu, 0x8208f4c1u, 0xf50fc457u, 0x65b0d9c6u, 0x12b7e950u,
    0x8bbeb8eau, 0xfcb9887cu, 0x62dd1ddfu, 0x15da2d49u, 0x8cd37cf3u, 0xfbd44c65u,
    0x4db26158u, 0x3ab551ceu, 0xa3bc0074u, 0xd4bb30e2u, 0x4adfa541u, 0x3dd895d7u,
    0xa4d1c46du, 0xd3d6f4fbu, 0x4369e96au, 0x346ed9fcu, 0xad678846u, 0xda60b8d0u,
    0x44042d73u, 0x33031de5u, 0xaa0a4c5fu, 0xdd0d7cc9u, 0x5005713cu, 0x270241aau,
    0xbe0b1010u, 0xc90c2086u, 0x5768b525u, 0x206f85b3u, 0xb966d409u, 0xce61e49fu,
    0x5edef90eu, 0x29d9c998u, 0xb0d09822u, 0xc7d7a8b4u, 0x59b33d17u, 0x2eb40d81u,
    0xb7bd5c3bu, 0xc0ba6cadu, 0xedb88320u, 0x9abfb3b6u, 0x03b6e20cu, 0x74b1d29au,
    0xead54739u, 0x9dd277afu, 0x04db2615u, 0x73dc1683u, 0xe3630b12u, 0x94643b84u,
    0x0d6d6a3eu, 0x7a6a5aa8u, 0xe40ecf0bu, 0x9309ff9du, 0x0a00ae27u, 0x7d079eb1u,
    0xf00f9344u, 0x8708a3d2u, 0x1e01f268u, 0x6906c2feu, 0xf762575du, 0x806567cbu,
    0x196c3671u, 0x6e6b06e7u, 0xfed41b76u, 0x89d32be0u, 0x10da7a5au, 0x67dd4accu,
    0xf9b9df6fu, 0x8ebeeff9u, 0x17b7be43u, 0x60b08ed5u, 0xd6d6a3e8u, 0xa1d1937eu,
    0x38d8c2c4u, 0x4fdff252u, 0xd1bb67f1u, 0xa6bc5767u, 0x3fb506ddu, 0x48b2364bu,
    0xd80d2bdau, 0xaf0a1b4cu, 0x36034af6u, 0x41047a60u, 0xdf60efc3u, 0xa867df55u,
    0x316e8eefu, 0x4669be79u, 0xcb61b38cu, 0xbc66831au, 0x256fd2a0u, 0x5268e236u,
    0xcc0c7795u, 0xbb0b4703u, 0x220216b9u, 0x5505262fu, 0xc5ba3bbeu, 0xb2bd0b28u,
    0x2bb45a92u, 0x5cb36a04u, 0xc2d7ffa7u, 0xb5d0cf31u, 0x2cd99e8bu, 0x5bdeae1du,
    0x9b64c2b0u, 0xec63f226u, 0x756aa39cu, 0x026d930au, 0x9c0906a9u, 0xeb0e363fu,
    0x72076785u, 0x05005713u, 0x95bf4a82u, 0xe2b87a14u, 0x7bb12baeu, 0x0cb61b38u,
    0x92d28e9bu, 0xe5d5be0du, 0x7cdcefb7u, 0x0bdbdf21u, 0x86d3d2d4u, 0xf1d4e242u,
    0x68ddb3f8u, 0x1fda836eu, 0x81be16cdu, 0xf6b9265bu, 0x6fb077e1u, 0x18b74777u,
    0x88085ae6u, 0xff0f6a70u, 0x66063bcau, 0x11010b5cu, 0x8f659effu, 0xf862ae69u,
    0x616bffd3u, 0x166ccf45u, 0xa00ae278u, 0xd70dd2eeu, 0x4e048354u, 0x3903b3c2u,
    0xa7672661u, 0xd06016f7u, 0x4969474du, 0x3e6e77dbu, 0xaed16a4au, 0xd9d65adcu,
    0x40df0b66u, 0x37d83bf0u, 0xa9bcae53u, 0xdebb9ec5u, 0x47b2cf7fu, 0x30b5ffe9u,
    0xbdbdf21cu, 0xcabac28au, 0x53b39330u, 0x24b4a3a6u, 0xbad03605u, 0xcdd70693u,
    0x54de5729u, 0x23d967bfu, 0xb3667a2eu, 0xc4614ab8u, 0x5d681b02u, 0x2a6f2b94u,
    0xb40bbe37u, 0xc30c8ea1u, 0x5a05df1bu, 0x2d02ef8du
};

uint32_t hil_crc32(const uint8_t *data, size_t n)
{
    uint32_t c = 0xFFFFFFFFu;
    size_t i;
    for (i = 0; i < n; i++)
        c = crc_table[(c ^ data[i]) & 0xFFu] ^ (c >> 8);
    return c ^ 0xFFFFFFFFu;
}

/* --- SHA-256 (FIPS 180-4) ----------------------------------------------------------------- */

typedef struct {
    uint32_t h[8];
    uint8_t block[64];
    size_t used;     /* bytes in block */
    uint64_t total;  /* bytes hashed */
} sha256_t;

static const uint32_t sha_k[64] = {
    0x428a2f98u, 0x71374491u, 0xb5c0fbcfu, 0xe9b5dba5u, 0x3956c25bu, 0x59f111f1u,
    0x923f82a4u, 0xab1c5ed5u, 0xd807aa98u, 0x12835b01u, 0x243185beu, 0x550c7dc3u,
    0x72be5d74u, 0x80deb1feu, 0x9bdc06a7u, 0xc19bf174u, 0xe49b69c1u, 0xefbe4786u,
    0x0fc19dc6u, 0x240ca1ccu, 0x2de92c6fu, 0x4a7484aau, 0x5cb0a9dcu, 0x76f988dau,
    0x983e5152u, 0xa831c66du, 0xb00327c8u, 0xbf597fc7u, 0xc6e00bf3u, 0xd5a79147u,
    0x06ca6351u, 0x14292967u, 0x27b70a85u, 0x2e1b2138u, 0x4d2c6dfcu, 0x53380d13u,
    0x650a7354u, 0x766a0abbu, 0x81c2c92eu, 0x92722c85u, 0xa2bfe8a1u, 0xa81a664bu,
    0xc24b8b70u, 0xc76c51a3u, 0xd192e819u, 0xd6990624u, 0xf40e3585u, 0x106aa070u,
    0x19a4c116u, 0x1e376c08u, 0x2748774cu, 0x34b0bcb5u, 0x391c0cb3u, 0x4ed8aa4au,
    0x5b9cca4fu, 0x682e6ff3u, 0x748f82eeu, 0x78a5636fu, 0x84c87814u, 0x8cc70208u,
    0x90befffau, 0xa4506cebu, 0xbef9a3f7u, 0xc67178f2u
};

static uint32_t ror(uint32_t x, unsigned n) { return (x >> n) | (x << (32u - n)); }

static uint32_t get_be32(const uint8_t *p)
{
    return ((uint32_t)p[0] << 24) | ((uint32_t)p[1] << 16) | ((uint32_t)p[2] << 8) | p[3];
}

static void sha256_block(sha256_t *s, const uint8_t *p)
{
    uint32_t w[64], a, b, c, d, e, f, g, h, t1, t2;
    int i;
    for (i = 0; i < 16; i++)
        w[i] = get_be32(p + 4 * i);
    for (i = 16; i < 64; i++) {
        uint32_t s0 = ror(w[i - 15], 7) ^ ror(w[i - 15], 18) ^ (w[i - 15] >> 3);
        uint32_t s1 = ror(w[i - 2], 17) ^ ror(w[i - 2], 19) ^ (w[i - 2] >> 10);
        w[i] = w[i - 16] + s0 + w[i - 7] + s1;
    }
    a = s->h[0]; b = s->h[1]; c = s->h[2]; d = s->h[3];
    e = s->h[4]; f = s->h[5]; g = s->h[6]; h = s->h[7];
    for (i = 0; i < 64; i++) {
        t1 = h + (ror(e, 6) ^ ror(e, 11) ^ ror(e, 25)) + ((e & f) ^ (~e & g)) + sha_k[i] + w[i];
        t2 = (ror(a, 2) ^ ror(a, 13) ^ ror(a, 22)) + ((a & b) ^ (a & c) ^ (b & c));
        h = g; g = f; f = e; e = d + t1;
        d = c; c = b; b = a; a = t1 + t2;
    }
    s->h[0] += a; s->h[1] += b; s->h[2] += c; s->h[3] += d;
    s->h[4] += e; s->h[5] += f; s->h[6] += g; s->h[7] += h;
}

static void sha256_init(sha256_t *s)
{
    static const uint32_t h0[8] = {0x6a09e667u, 0xbb67ae85u, 0x3c6ef372u, 0xa54ff53au,
                                   0x510e527fu, 0x9b05688cu, 0x1f83d9abu, 0x5be0cd19u};
    memcpy(s->h, h0, sizeof h0);
    s->used = 0;
    s->total = 0;
}

static void sha256_update(sha256_t *s, const uint8_t *data, size_t n)
{
    s->total += n;
    while (n > 0) {
        size_t take = 64 - s->used;
        if (take > n)
            take = n;
        memcpy(s->block + s->used, data, take);
        s->used += take;
        data += take;
        n -= take;
        if (s->used == 64) {
            sha256_block(s, s->block);
            s->used = 0;
        }
    }
}

static void sha256_final(sha256_t *s, uint8_t out[HIL_SHA256_SIZE])
{
    uint64_t bits = s->total * 8;
    int i;
    s->block[s->used++] = 0x80;
    if (s->used > 56) {
        memset(s->block + s->used, 0, 64 - s->used);
        sha256_block(s, s->block);
        s->used = 0;
    }
    memset(s->block + s->used, 0, 56 - s->used);
    for (i = 0; i < 8; i++)
        s->block[56 + i] = (uint8_t)(bits >> (56 - 8 * i));
    sha256_block(s, s->block);
    for (i = 0; i < 8; i++) {
        out[4 * i] = (uint8_t)(s->h[i] >> 24);
        out[4 * i + 1] = (uint8_t)(s->h[i] >> 16);
        out[4 * i + 2] = (uint8_t)(s->h[i] >> 8);
        out[4 * i + 3] = (uint8_t)s->h[i];
    }
}

void hil_sha256(const uint8_t *data, size_t n, uint8_t out[HIL_SHA256_SIZE])
{
    sha256_t s;
    sha256_init(&s);
    sha256_update(&s, data, n);
    sha256_final(&s, out);
}

/* --- HMAC-SHA256 (RFC 2104) ------------------------------------------------------------- */

void hil_hmac_sha256(const uint8_t *key, size_t key_len, const uint8_t *data, size_t n,
                     uint8_t out[HIL_SHA256_SIZE])
{
    uint8_t k0[64], pad[64], inner[HIL_SHA256_SIZE];
    sha256_t s;
    int i;
    memset(k0, 0, sizeof k0);
    if (key_len > sizeof k0)
        hil_sha256(key, key_len, k0);  /* a key longer than the block is hashed first */
    else if (key_len > 0)
        memcpy(k0, key, key_len);
    for (i = 0; i < 64; i++)
        pad[i] = k0[i] ^ 0x36u;
    sha256_init(&s);
    sha256_update(&s, pad, sizeof pad);
    sha256_update(&s, data, n);
    sha256_final(&s, inner);
    for (i = 0; i < 64; i++)
        pad[i] = k0[i] ^ 0x5cu;
    sha256_init(&s);
    sha256_update(&s, pad, sizeof pad);
    sha256_update(&s, inner, sizeof inner);
    sha256_final(&s, out);
}

/* --- sequence numbers ------------------------------------------------------------------- */

uint32_t hil_next_seq(uint32_t seq)
{
    seq += 1u;
    return seq ? seq : 1u;
}

int hil_seq_newer(uint32_t a, uint32_t b)
{
    uint32_t d = a - b;  /* modulo 2^32 */
    return d != 0 && d < 0x80000000u;
}

/* --- tag and seal ----------------------------------------------------------------------- */

static int key_bad(const uint8_t *key, size_t key_len)
{
    return key != NULL && key_len < HIL_KEY_MIN_BYTES;
}

static void compute_tag(const uint8_t *key, size_t key_len, const uint8_t *data, size_t n,
                        uint8_t tag[HIL_TAG_SIZE])
{
    uint8_t mac[HIL_SHA256_SIZE];
    hil_hmac_sha256(key, key_len, data, n, mac);
    memcpy(tag, mac, HIL_TAG_SIZE);
}

/* Compare without an early exit: the time taken says nothing about where a forgery differs. */
static int same_tag(const uint8_t *a, const uint8_t *b)
{
    unsigned diff = 0;
    int i;
    for (i = 0; i < HIL_TAG_SIZE; i++)
        diff |= (unsigned)(a[i] ^ b[i]);
    return diff == 0;
}

static int zero_tag(const uint8_t *tag)
{
    static const uint8_t zeros[HIL_TAG_SIZE];
    return memcmp(tag, zeros, HIL_TAG_SIZE) == 0;
}

static void put_header(uint8_t *out, uint8_t type, uint16_t size, int keyed, uint32_t seq,
                       uint32_t session, int64_t stamp_ns)
{
    out[0] = HIL_MAGIC_0;
    out[1] = HIL_MAGIC_1;
    out[OFF(hil_header_t, version)] = HIL_VERSION;
    out[OFF(hil_header_t, type)] = type;
    put_u16(out + OFF(hil_header_t, length), size);
    put_u16(out + OFF(hil_header_t, flags), keyed ? HIL_FLAG_AUTH : 0u);
    put_u32(out + OFF(hil_header_t, seq), seq);
    put_u32(out + OFF(hil_header_t, session), session);
    put_i64(out + OFF(hil_header_t, stamp_ns), stamp_ns);
}

/* Tag (HMAC or zeros) over every byte before it, then the CRC over every byte before it. */
static void seal(uint8_t *out, size_t n, const uint8_t *key, size_t key_len)
{
    uint8_t *tag = out + n - HIL_TRAILER_SIZE;
    if (key != NULL)
        compute_tag(key, key_len, out, n - HIL_TRAILER_SIZE, tag);
    else
        memset(tag, 0, HIL_TAG_SIZE);
    put_u32(out + n - 4, hil_crc32(out, n - 4));
}

/* --- value checks, shared by encode and decode (hil.protocol.wire's order) ------------------------ */

static int is_finite(double x) { return isfinite(x) != 0; }
static int unit(double x) { return x >= -1.0 && x <= 1.0; }  /* false for NaN */

static int check_common(uint32_t seq, int64_t stamp_ns)
{
    if (seq == 0 || stamp_ns < 0)
        return HIL_ERR_VALUE;
    return HIL_OK;
}

static int check_channel(uint32_t channels, uint32_t bit, double v)
{
    if (channels & bit)
        return is_finite(v) ? HIL_OK : HIL_ERR_VALUE;
    return isnan(v) ? HIL_OK : HIL_ERR_VALUE;  /* absent: any NaN */
}

static int check_state(const hil_state_t *s)
{
    int r;
    if ((r = check_common(s->seq, s->stamp_ns)) != HIL_OK)
        return r;
    if ((s->status & ~(uint32_t)HIL_STATUS_ALL) || (s->channels & ~(uint32_t)HIL_CHANNEL_ALL))
        return HIL_ERR_FLAGS;
    if (!is_finite(s->position_m))
        return HIL_ERR_VALUE;
    if (check_channel(s->channels, HIL_CHANNEL_VELOCITY, s->velocity_m_s)
        || check_channel(s->channels, HIL_CHANNEL_LOAD_PRESSURE, s->load_pressure_pa)
        || check_channel(s->channels, HIL_CHANNEL_SPOOL, s->spool)
        || check_channel(s->channels, HIL_CHANNEL_VALVE, s->valve_applied))
        return HIL_ERR_VALUE;
    if ((s->channels & HIL_CHANNEL_SPOOL) && !unit(s->spool))
        return HIL_ERR_VALUE;
    if ((s->channels & HIL_CHANNEL_VALVE) && !unit(s->valve_applied))
        return HIL_ERR_VALUE;
    return HIL_OK;
}

static int check_command(const hil_command_t *c, unsigned lax)
{
    int r;
    if ((r = check_common(c->seq, c->stamp_ns)) != HIL_OK)
        return r;
    if (!(lax & HIL_LAX_VALUE_U) && !unit(c->u))
        return HIL_ERR_VALUE;
    if (c->echo_stamp_ns < 0 || (c->echo_seq == 0 && c->echo_stamp_ns != 0))
        return HIL_ERR_VALUE;
    if (c->controller_id == 0)
        return HIL_ERR_VALUE;
    return HIL_OK;
}

static int check_hello(const hil_hello_t *h)
{
    int r;
    if ((r = check_common(h->seq, h->stamp_ns)) != HIL_OK)
        return r;
    if (h->reserved != 0)
        return HIL_ERR_FLAGS;
    if (h->role != HIL_ROLE_PLANT && h->role != HIL_ROLE_CONTROLLER)
        return HIL_ERR_VALUE;
    if (h->proto_min < 1 || h->proto_min > h->proto_max)
        return HIL_ERR_VALUE;
    if (h->proto_min > HIL_VERSION || h->proto_max < HIL_VERSION)
        return HIL_ERR_VALUE;  /* the range must include the frame's own version */
    if (h->period_ns == 0)
        return HIL_ERR_VALUE;
    return HIL_OK;
}

/* --- encoders --------------------------------------------------------------------------- */

int hil_encode_state(const hil_state_t *s, const uint8_t *key, size_t key_len,
                     uint8_t out[HIL_STATE_SIZE])
{
    int r;
    if (key_len == 0)
        key = NULL;
    if (key_bad(key, key_len))
        return HIL_ERR_CONFIG;
    if ((r = check_state(s)) != HIL_OK)
        return r;
    put_header(out, HIL_TYPE_STATE, HIL_STATE_SIZE, key != NULL, s->seq, s->session,
               s->stamp_ns);
    put_f64(out + OFF(hil_state_t, position_m), s->position_m);
    put_u32(out + OFF(hil_state_t, status), s->status);
    put_u32(out + OFF(hil_state_t, applied_seq), s->applied_seq);
    put_u32(out + OFF(hil_state_t, channels), s->channels);
    put_u32(out + OFF(hil_state_t, owner), s->owner);
    put_f64(out + OFF(hil_state_t, velocity_m_s), s->velocity_m_s);
    put_f64(out + OFF(hil_state_t, load_pressure_pa), s->load_pressure_pa);
    put_f64(out + OFF(hil_state_t, spool), s->spool);
    put_f64(out + OFF(hil_state_t, valve_applied), s->valve_applied);
    seal(out, HIL_STATE_SIZE, key, key_len);
    return HIL_OK;
}

int hil_encode_command(const hil_command_t *c, const uint8_t *key, size_t key_len,
                       uint8_t out[HIL_COMMAND_SIZE])
{
    int r;
    if (key_len == 0)
        key = NULL;
    if (key_bad(key, key_len))
        return HIL_ERR_CONFIG;
    if ((r = check_command(c, 0)) != HIL_OK)
        return r;
    put_header(out, HIL_TYPE_COMMAND, HIL_COMMAND_SIZE, key != NULL, c->seq, c->session,
               c->stamp_ns);
    put_f64(out + OFF(hil_command_t, u), c->u);
    put_u32(out + OFF(hil_command_t, echo_seq), c->echo_seq);
    put_u32(out + OFF(hil_command_t, controller_id), c->controller_id);
    put_i64(out + OFF(hil_command_t, echo_stamp_ns), c->echo_stamp_ns);
    seal(out, HIL_COMMAND_SIZE, key, key_len);
    return HIL_OK;
}

int hil_encode_hello(const hil_hello_t *h, const uint8_t *key, size_t key_len,
                     uint8_t out[HIL_HELLO_SIZE])
{
    hil_hello_t v = *h;
    int r;
    if (key_len == 0)
        key = NULL;
    if (key_bad(key, key_len))
        return HIL_ERR_CONFIG;
    v.reserved = 0;
    if ((r = check_hello(&v)) != HIL_OK)
        return r;
    put_header(out, HIL_TYPE_HELLO, HIL_HELLO_SIZE, key != NULL, v.seq, v.session, v.stamp_ns);
    out[OFF(hil_hello_t, role)] = v.role;
    out[OFF(hil_hello_t, proto_min)] = v.proto_min;
    out[OFF(hil_hello_t, proto_max)] = v.proto_max;
    out[OFF(hil_hello_t, reserved)] = 0;
    put_u32(out + OFF(hil_hello_t, period_ns), v.period_ns);
    put_u64(out + OFF(hil_hello_t, nonce), v.nonce);
    seal(out, HIL_HELLO_SIZE, key, key_len);
    return HIL_OK;
}

/* --- decoder ---------------------------------------------------------------------------- */

static size_t size_of_type(uint8_t type)
{
    switch (type) {
    case HIL_TYPE_STATE: return HIL_STATE_SIZE;
    case HIL_TYPE_COMMAND: return HIL_COMMAND_SIZE;
    case HIL_TYPE_HELLO: return HIL_HELLO_SIZE;
    default: return 0;
    }
}

static void get_header(const uint8_t *d, hil_header_t *h)
{
    h->magic[0] = d[0];
    h->magic[1] = d[1];
    h->version = d[OFF(hil_header_t, version)];
    h->type = d[OFF(hil_header_t, type)];
    h->length = get_u16(d + OFF(hil_header_t, length));
    h->flags = get_u16(d + OFF(hil_header_t, flags));
    h->seq = get_u32(d + OFF(hil_header_t, seq));
    h->session = get_u32(d + OFF(hil_header_t, session));
    h->stamp_ns = get_i64(d + OFF(hil_header_t, stamp_ns));
}

/* The trailer of every type sits at the same place relative to the end. */
static void get_trailer(const uint8_t *d, size_t n, uint8_t *tag, uint32_t *crc)
{
    memcpy(tag, d + n - HIL_TRAILER_SIZE, HIL_TAG_SIZE);
    *crc = get_u32(d + n - 4);
}

static void unpack(const uint8_t *d, size_t n, hil_frame_t *out)
{
    get_header(d, &out->f.header);  /* every frame struct starts with the header's fields */
    switch (out->type) {
    case HIL_TYPE_STATE: {
        hil_state_t *s = &out->f.state;
        uint8_t tag[HIL_TAG_SIZE];
        uint32_t crc;
        s->position_m = get_f64(d + OFF(hil_state_t, position_m));
        s->status = get_u32(d + OFF(hil_state_t, status));
        s->applied_seq = get_u32(d + OFF(hil_state_t, applied_seq));
        s->channels = get_u32(d + OFF(hil_state_t, channels));
        s->owner = get_u32(d + OFF(hil_state_t, owner));
        s->velocity_m_s = get_f64(d + OFF(hil_state_t, velocity_m_s));
        s->load_pressure_pa = get_f64(d + OFF(hil_state_t, load_pressure_pa));
        s->spool = get_f64(d + OFF(hil_state_t, spool));
        s->valve_applied = get_f64(d + OFF(hil_state_t, valve_applied));
        get_trailer(d, n, tag, &crc);
        memcpy(s->tag, tag, HIL_TAG_SIZE);
        s->crc32 = crc;
        break;
    }
    case HIL_TYPE_COMMAND: {
        hil_command_t *c = &out->f.command;
        uint8_t tag[HIL_TAG_SIZE];
        uint32_t crc;
        c->u = get_f64(d + OFF(hil_command_t, u));
        c->echo_seq = get_u32(d + OFF(hil_command_t, echo_seq));
        c->controller_id = get_u32(d + OFF(hil_command_t, controller_id));
        c->echo_stamp_ns = get_i64(d + OFF(hil_command_t, echo_stamp_ns));
        get_trailer(d, n, tag, &crc);
        memcpy(c->tag, tag, HIL_TAG_SIZE);
        c->crc32 = crc;
        break;
    }
    default: {
        hil_hello_t *h = &out->f.hello;
        uint8_t tag[HIL_TAG_SIZE];
        uint32_t crc;
        h->role = d[OFF(hil_hello_t, role)];
        h->proto_min = d[OFF(hil_hello_t, proto_min)];
        h->proto_max = d[OFF(hil_hello_t, proto_max)];
        h->reserved = d[OFF(hil_hello_t, reserved)];
        h->period_ns = get_u32(d + OFF(hil_hello_t, period_ns));
        h->nonce = get_u64(d + OFF(hil_hello_t, nonce));
        get_trailer(d, n, tag, &crc);
        memcpy(h->tag, tag, HIL_TAG_SIZE);
        h->crc32 = crc;
        break;
    }
    }
}

int hil_decode(const uint8_t *d, size_t n, const hil_decode_opts_t *opts, hil_frame_t *out)
{
    const uint8_t *key = opts->key_len ? opts->key : NULL;
    size_t size;
    uint16_t flags;
    uint8_t tag[HIL_TAG_SIZE];
    uint32_t crc;

    if (key_bad(key, opts->key_len) || (opts->verify && key == NULL))
        return HIL_ERR_CONFIG;
    memset(out, 0, sizeof *out);
    if (n < HIL_MIN_FRAME_SIZE)
        return HIL_ERR_SIZE;
    if (d[0] != HIL_MAGIC_0 || d[1] != HIL_MAGIC_1)
        return HIL_ERR_MAGIC;
    if (d[OFF(hil_header_t, version)] != HIL_VERSION && !(opts->lax & HIL_LAX_VERSION)) {
        out->peer_version = d[OFF(hil_header_t, version)];
        return HIL_ERR_VERSION;
    }
    out->type = d[OFF(hil_header_t, type)];
    size = size_of_type(out->type);
    if (size == 0)
        return HIL_ERR_TYPE;
    if (opts->lax & HIL_LAX_SIZE) {
        if (n < size || get_u16(d + OFF(hil_header_t, length)) != n)
            return HIL_ERR_SIZE;
    } else if (n != size || get_u16(d + OFF(hil_header_t, length)) != size) {
        return HIL_ERR_SIZE;
    }
    get_trailer(d, n, tag, &crc);
    if (hil_crc32(d, n - 4) != crc && !(opts->lax & HIL_LAX_CRC))
        return HIL_ERR_CRC;
    unpack(d, n, out);
    flags = out->f.header.flags;
    if (flags & ~(unsigned)HIL_FLAG_AUTH && !(opts->lax & HIL_LAX_FLAGS))
        return HIL_ERR_FLAGS;
    if (opts->verify) {
        uint8_t want[HIL_TAG_SIZE];
        if (!(flags & HIL_FLAG_AUTH))
            return HIL_ERR_AUTH;
        compute_tag(key, opts->key_len, d, n - HIL_TRAILER_SIZE, want);
        if (!same_tag(want, tag))
            return HIL_ERR_AUTH;
    } else if (!zero_tag(tag) != !!(flags & HIL_FLAG_AUTH)) {
        return HIL_ERR_FLAGS;  /* one encoding per frame: a tag iff the flag */
    }
    if (opts->check_session && out->type != HIL_TYPE_HELLO
        && out->f.header.session != opts->session)
        return HIL_ERR_SESSION;
    switch (out->type) {
    case HIL_TYPE_STATE: return check_state(&out->f.state);
    case HIL_TYPE_COMMAND: return check_command(&out->f.command, opts->lax);
    default: return check_hello(&out->f.hello);
    }
}

int hil_frame_length(const uint8_t *prefix, size_t n)
{
    uint16_t length;
    if (n < HIL_PREFIX_SIZE)
        return 0;
    if (prefix[0] != HIL_MAGIC_0 || prefix[1] != HIL_MAGIC_1)
        return -HIL_ERR_MAGIC;
    length = get_u16(prefix + OFF(hil_header_t, length));
    if (length < HIL_MIN_FRAME_SIZE || length > HIL_MAX_FRAME_SIZE)
        return -HIL_ERR_SIZE;
    return length;
}

int hil_authentic(const uint8_t *d, size_t n, const uint8_t *key, size_t key_len)
{
    uint8_t want[HIL_TAG_SIZE];
    if (key == NULL || key_len < HIL_KEY_MIN_BYTES || n < HIL_MIN_FRAME_SIZE)
        return 0;
    if (!(get_u16(d + OFF(hil_header_t, flags)) & HIL_FLAG_AUTH))
        return 0;
    compute_tag(key, key_len, d, n - HIL_TRAILER_SIZE, want);
    return same_tag(want, d + n - HIL_TRAILER_SIZE);
}
