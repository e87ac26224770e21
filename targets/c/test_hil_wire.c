/* test_hil_wire.c: self-test of hil_wire.c, and a filter that lets tests/test_c_target.py
 * compare the C codec with hil.protocol.wire on any corpus.
 *
 *   test_hil_wire                          known answers (RFC 4231 HMAC-SHA256 cases 1-7,
 *                                          SHA-256, CRC-32, the doc's signed COMMAND);
 *                                          exit 0 if all pass
 *   test_hil_wire decode KEYHEX|- [--session N] [--no-verify]
 *       stdin: one frame a line, hex. stdout, one line each:
 *         ok TYPE name=value ...            every field in layout order
 *         reject REASON [peer_version=N]    REASON as hil.protocol.wire's FrameError.reason
 *       With a key the decoder verifies tags unless --no-verify (hil.protocol.wire's default).
 *   test_hil_wire encode KEYHEX|-
 *       stdin: TYPE name=value ... (fields not named are 0); stdout: ok HEX or reject REASON
 *
 * TYPE is state, command or hello; integers are decimal, doubles the 16 hex digits of their
 * IEEE 754 bits (exact, NaN payloads included), byte arrays hex. Output is flushed per line,
 * so a test can keep one process and talk to it line by line.
 */
#include "hil_wire.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* --- self-test -------------------------------------------------------------------------- */

static int failures;

static int unhex(const char *hex, uint8_t *out, size_t max)
{
    size_t n = strlen(hex), i;
    if (n % 2 || n / 2 > max)
        return -1;
    for (i = 0; i < n / 2; i++) {
        unsigned v;
        if (sscanf(hex + 2 * i, "%2x", &v) != 1)
            return -1;
        out[i] = (uint8_t)v;
    }
    return (int)(n / 2);
}

static void tohex(const uint8_t *p, size_t n, char *out)
{
    size_t i;
    for (i = 0; i < n; i++)
        sprintf(out + 2 * i, "%02x", p[i]);
    out[2 * n] = '\0';
}

static void expect_hex(const char *what, const uint8_t *got, size_t n, const char *want)
{
    char hex[2 * 512 + 1];
    tohex(got, n, hex);
    if (strcmp(hex, want) != 0) {
        printf("FAIL %s: got %s, want %s\n", what, hex, want);
        failures++;
    } else {
        printf("ok   %s\n", what);
    }
}

static void fill(uint8_t *p, uint8_t v, size_t n) { memset(p, v, n); }

static void self_test(void)
{
    /* RFC 4231 section 4: HMAC-SHA256 test cases 1-7 (case 5 truncated to 128 bits). */
    static const char *const rfc_mac[7] = {
        "b0344c61d8db38535ca8afceaf0bf12b881dc200c9833da726e9376c2e32cff7",
        "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843",
        "773ea91e36800e46854db8ebd09181a72959098b3ef8c122d9635514ced565fe",
        "82558a389a443c0ea4cc819899f2083a85f0faa3e578f8077a2e3ff46729665b",
        "a3b6167473100ee06e0c796c2955552b",
        "60e431591ee0b67f0d8a26aacbf5b77f8e0bc6213728c5140546040f0ee37f54",
        "9b09ffa71b942fcb27635fbcd5b0e944bfdc63644f0713938a7f51535c3a35e2"};
    static const char case7[] = "This is a test using a larger than block-size key and a larger "
                                "than block-size data. The key needs to be hashed before being "
                                "used by the HMAC algorithm.";
    uint8_t key[131], data[160], mac[HIL_SHA256_SIZE];
    size_t klen, dlen;
    int i;
    for (i = 1; i <= 7; i++) {
        char name[32];
        switch (i) {
        case 1: klen = 20; fill(key, 0x0b, klen); dlen = 8; memcpy(data, "Hi There", 8); break;
        case 2:
            klen = 4; memcpy(key, "Jefe", 4);
            dlen = 28; memcpy(data, "what do ya want for nothing?", 28);
            break;
        case 3: klen = 20; fill(key, 0xaa, klen); dlen = 50; fill(data, 0xdd, dlen); break;
        case 4: {
            size_t j;
            klen = 25;
            for (j = 0; j < klen; j++)
                key[j] = (uint8_t)(j + 1);
            dlen = 50; fill(data, 0xcd, dlen);
            break;
        }
        case 5:
            klen = 20; fill(key, 0x0c, klen);
            dlen = 20; memcpy(data, "Test With Truncation", 20);
            break;
        case 6:
            klen = 131; fill(key, 0xaa, klen);
            dlen = 54; memcpy(data, "Test Using Larger Than Block-Size Key - Hash Key First", 54);
            break;
        default:
            klen = 131; fill(key, 0xaa, klen);
            dlen = sizeof case7 - 1; memcpy(data, case7, dlen);
            break;
        }
        hil_hmac_sha256(key, klen, data, dlen, mac);
        sprintf(name, "RFC 4231 case %d", i);
        expect_hex(name, mac, i == 5 ? 16 : HIL_SHA256_SIZE, rfc_mac[i - 1]);
    }

    hil_sha256((const uint8_t *)"abc", 3, mac);
    expect_hex("SHA-256(\"abc\")", mac,
               HIL_SHA256_SIZE, "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
    hil_sha256((const uint8_t *)"", 0, mac);
    expect_hex("SHA-256(\"\")", mac,
               HIL_SHA256_SIZE, "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
    hil_sha256((const uint8_t *)"abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq", 56,
               mac);  /* 56 bytes: the padding spills into a second block */
    expect_hex("SHA-256(448-bit message)", mac,
               HIL_SHA256_SIZE, "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1");

    if (hil_crc32((const uint8_t *)"123456789", 9) != 0xCBF43926u) {
        printf("FAIL crc32(\"123456789\") = 0x%08lx\n",
               (unsigned long)hil_crc32((const uint8_t *)"123456789", 9));
        failures++;
    } else {
        printf("ok   crc32(\"123456789\") == 0xCBF43926\n");
    }

    { /* docs/protocol.md's signed COMMAND example, key 00 01 ... 1f */
        hil_command_t c;
        hil_frame_t back;
        hil_decode_opts_t opts;
        uint8_t out[HIL_COMMAND_SIZE];
        int r;
        memset(&c, 0, sizeof c);
        for (i = 0; i < 32; i++)
            key[i] = (uint8_t)i;
        c.seq = 618;
        c.session = 0x5eed0001u;
        c.stamp_ns = INT64_C(1760000000125556789);
        c.u = -0.125;
        c.echo_seq = 1234;
        c.controller_id = 0xc0de0042u;
        c.echo_stamp_ns = INT64_C(1760000000123456789);
        r = hil_encode_command(&c, key, 32, out);
        if (r != HIL_OK) {
            printf("FAIL encode doc COMMAND: %s\n", hil_reason(r));
            failures++;
        }
        expect_hex("doc COMMAND example", out, sizeof out,
                   "484c0102440001006a0200000100ed5e35d82bdcacc66c18000000000000c0bf"
                   "d20400004200dec015cd0bdcacc66c18020709ffb344132018171ca607f74dae"
                   "b3029040");
        memset(&opts, 0, sizeof opts);
        opts.key = key;
        opts.key_len = 32;
        opts.verify = 1;
        r = hil_decode(out, sizeof out, &opts, &back);
        if (r != HIL_OK || back.f.command.controller_id != c.controller_id) {
            printf("FAIL decode doc COMMAND: %s\n", hil_reason(r));
            failures++;
        }
        out[30] ^= 1;  /* damage one bit of u: the CRC says so before anything else */
        r = hil_decode(out, sizeof out, &opts, &back);
        if (r != HIL_ERR_CRC) {
            printf("FAIL damaged COMMAND: %s, want crc\n", hil_reason(r));
            failures++;
        }
    }
}

/* --- filter: the field table ------------------------------------------------------------ */

typedef struct {
    const char *name;
    size_t offset;  /* in the host struct */
    size_t size;
    char kind;      /* u unsigned, i signed, d double, b bytes */
} field_t;

#define FIELD(T, f, kind) {#f, offsetof(T, f), sizeof(((T *)0)->f), kind}
#define HEADER(T)                                                                      \
    FIELD(T, magic, 'b'), FIELD(T, version, 'u'), FIELD(T, type, 'u'),                \
        FIELD(T, length, 'u'), FIELD(T, flags, 'u'), FIELD(T, seq, 'u'),              \
        FIELD(T, session, 'u'), FIELD(T, stamp_ns, 'i')

static const field_t state_fields[] = {
    HEADER(hil_state_t), FIELD(hil_state_t, position_m, 'd'), FIELD(hil_state_t, status, 'u'),
    FIELD(hil_state_t, applied_seq, 'u'), FIELD(hil_state_t, channels, 'u'),
    FIELD(hil_state_t, owner, 'u'), FIELD(hil_state_t, velocity_m_s, 'd'),
    FIELD(hil_state_t, load_pressure_pa, 'd'), FIELD(hil_state_t, spool, 'd'),
    FIELD(hil_state_t, valve_applied, 'd'), FIELD(hil_state_t, tag, 'b'),
    FIELD(hil_state_t, crc32, 'u'), {NULL, 0, 0, 0}};
static const field_t command_fields[] = {
    HEADER(hil_command_t), FIELD(hil_command_t, u, 'd'), FIELD(hil_command_t, echo_seq, 'u'),
    FIELD(hil_command_t, controller_id, 'u'), FIELD(hil_command_t, echo_stamp_ns, 'i'),
    FIELD(hil_command_t, tag, 'b'), FIELD(hil_command_t, crc32, 'u'), {NULL, 0, 0, 0}};
static const field_t hello_fields[] = {
    HEADER(hil_hello_t), FIELD(hil_hello_t, role, 'u'), FIELD(hil_hello_t, proto_min, 'u'),
    FIELD(hil_hello_t, proto_max, 'u'), FIELD(hil_hello_t, reserved, 'u'),
    FIELD(hil_hello_t, period_ns, 'u'), FIELD(hil_hello_t, nonce, 'u'),
    FIELD(hil_hello_t, tag, 'b'), FIELD(hil_hello_t, crc32, 'u'), {NULL, 0, 0, 0}};

static const field_t *fields_of(uint8_t type, const char **name)
{
    switch (type) {
    case HIL_TYPE_STATE: *name = "state"; return state_fields;
    case HIL_TYPE_COMMAND: *name = "command"; return command_fields;
    default: *name = "hello"; return hello_fields;
    }
}

/* Host-order integer of 1, 2, 4 or 8 bytes at p (a struct member, possibly unaligned). */
static unsigned long long load_uint(const void *p, size_t size)
{
    uint8_t u8; uint16_t u16; uint32_t u32; uint64_t u64;
    switch (size) {
    case 1: memcpy(&u8, p, 1); return u8;
    case 2: memcpy(&u16, p, 2); return u16;
    case 4: memcpy(&u32, p, 4); return u32;
    default: memcpy(&u64, p, 8); return u64;
    }
}

static void store_uint(void *p, size_t size, unsigned long long v)
{
    uint8_t u8 = (uint8_t)v; uint16_t u16 = (uint16_t)v; uint32_t u32 = (uint32_t)v;
    uint64_t u64 = v;
    switch (size) {
    case 1: memcpy(p, &u8, 1); break;
    case 2: memcpy(p, &u16, 2); break;
    case 4: memcpy(p, &u32, 4); break;
    default: memcpy(p, &u64, 8); break;
    }
}

static void print_frame(const hil_frame_t *fr)
{
    const char *name;
    const field_t *f = fields_of(fr->type, &name);
    const uint8_t *base = (const uint8_t *)&fr->f;
    printf("ok %s", name);
    for (; f->name; f++) {
        const uint8_t *p = base + f->offset;
        if (f->kind == 'b') {
            char hex[2 * HIL_TAG_SIZE + 1];
            tohex(p, f->size, hex);
            printf(" %s=%s", f->name, hex);
        } else if (f->kind == 'i') {
            int64_t v;
            memcpy(&v, p, sizeof v);
            printf(" %s=%lld", f->name, (long long)v);
        } else if (f->kind == 'd') {
            printf(" %s=%016llx", f->name, load_uint(p, 8));  /* the double's bits */
        } else {
            printf(" %s=%llu", f->name, load_uint(p, f->size));
        }
    }
    printf("\n");
}

/* --- filter: decode and encode ---------------------------------------------------------- */

static int parse_key(const char *arg, uint8_t *key, size_t *key_len)
{
    int n;
    *key_len = 0;
    if (strcmp(arg, "-") == 0)
        return 0;
    n = unhex(arg, key, 256);
    if (n < HIL_KEY_MIN_BYTES)
        return -1;
    *key_len = (size_t)n;
    return 0;
}

static void chomp(char *line)
{
    size_t n = strlen(line);
    while (n && (line[n - 1] == '\n' || line[n - 1] == '\r'))
        line[--n] = '\0';
}

static int run_decode(hil_decode_opts_t *opts)
{
    char line[4 * HIL_MAX_FRAME_SIZE];
    uint8_t buf[2 * HIL_MAX_FRAME_SIZE];
    while (fgets(line, sizeof line, stdin)) {
        hil_frame_t fr;
        int n, r;
        chomp(line);
        n = unhex(line, buf, sizeof buf);
        if (n < 0) {
            printf("error badhex\n");
        } else {
            r = hil_decode(buf, (size_t)n, opts, &fr);
            if (r == HIL_OK)
                print_frame(&fr);
            else if (r == HIL_ERR_VERSION)
                printf("reject version peer_version=%u\n", (unsigned)fr.peer_version);
            else
                printf("reject %s\n", hil_reason(r));
        }
        fflush(stdout);
    }
    return 0;
}

static int set_field(uint8_t *base, const field_t *fields, const char *tok)
{
    const char *eq = strchr(tok, '=');
    const field_t *f;
    if (!eq)
        return -1;
    for (f = fields; f->name; f++) {
        if (strlen(f->name) == (size_t)(eq - tok) && strncmp(f->name, tok, (size_t)(eq - tok)) == 0)
            break;
    }
    if (!f->name)
        return -1;
    eq++;
    if (f->kind == 'b')
        return unhex(eq, base + f->offset, f->size) == (int)f->size ? 0 : -1;
    if (f->kind == 'i') {
        int64_t v = (int64_t)strtoll(eq, NULL, 10);
        memcpy(base + f->offset, &v, sizeof v);
    } else if (f->kind == 'd') {
        store_uint(base + f->offset, 8, strtoull(eq, NULL, 16));
    } else {
        store_uint(base + f->offset, f->size, strtoull(eq, NULL, 10));
    }
    return 0;
}

static int run_encode(const uint8_t *key, size_t key_len)
{
    char line[4096];
    while (fgets(line, sizeof line, stdin)) {
        hil_frame_t fr;
        const field_t *fields;
        const char *name;
        char *tok;
        uint8_t out[HIL_MAX_FRAME_SIZE];
        size_t n = 0;
        int r = HIL_OK, bad = 0;
        chomp(line);
        memset(&fr, 0, sizeof fr);
        tok = strtok(line, " ");
        if (tok && strcmp(tok, "state") == 0)
            fr.type = HIL_TYPE_STATE;
        else if (tok && strcmp(tok, "command") == 0)
            fr.type = HIL_TYPE_COMMAND;
        else if (tok && strcmp(tok, "hello") == 0)
            fr.type = HIL_TYPE_HELLO;
        else
            bad = 1;
        fields = fields_of(fr.type, &name);
        while (!bad && (tok = strtok(NULL, " ")) != NULL)
            bad = set_field((uint8_t *)&fr.f, fields, tok) != 0;
        if (bad) {
            printf("error badline\n");
            fflush(stdout);
            continue;
        }
        switch (fr.type) {
        case HIL_TYPE_STATE:
            r = hil_encode_state(&fr.f.state, key, key_len, out); n = HIL_STATE_SIZE; break;
        case HIL_TYPE_COMMAND:
            r = hil_encode_command(&fr.f.command, key, key_len, out); n = HIL_COMMAND_SIZE; break;
        default:
            r = hil_encode_hello(&fr.f.hello, key, key_len, out); n = HIL_HELLO_SIZE; break;
        }
        if (r == HIL_OK) {
            char hex[2 * HIL_MAX_FRAME_SIZE + 1];
            tohex(out, n, hex);
            printf("ok %s\n", hex);
        } else {
            printf("reject %s\n", hil_reason(r));
        }
        fflush(stdout);
    }
    return 0;
}

static int usage(void)
{
    fprintf(stderr, "usage: test_hil_wire\n"
                    "       test_hil_wire decode KEYHEX|- [--session N] [--no-verify]\n"
                    "       test_hil_wire encode KEYHEX|-\n");
    return 2;
}

int main(int argc, char **argv)
{
    static uint8_t key[256];
    size_t key_len;
    if (argc == 1) {
        self_test();
        printf(failures ? "%d FAILED\n" : "all passed\n", failures);
        return failures ? 1 : 0;
    }
    if (argc < 3 || parse_key(argv[2], key, &key_len) != 0)
        return usage();
    if (strcmp(argv[1], "decode") == 0) {
        hil_decode_opts_t opts;
        int i;
        memset(&opts, 0, sizeof opts);
        opts.key = key_len ? key : NULL;
        opts.key_len = key_len;
        opts.verify = key_len != 0;
        for (i = 3; i < argc; i++) {
            if (strcmp(argv[i], "--no-verify") == 0) {
                opts.verify = 0;
            } else if (strcmp(argv[i], "--session") == 0 && i + 1 < argc) {
                opts.check_session = 1;
                opts.session = (uint32_t)strtoul(argv[++i], NULL, 0);
            } else {
                return usage();
            }
        }
        return run_decode(&opts);
    }
    if (strcmp(argv[1], "encode") == 0 && argc == 3)
        return run_encode(key_len ? key : NULL, key_len);
    return usage();
}
