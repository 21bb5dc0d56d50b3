#include "udpe_proto.h"
#include <string.h>

uint16_t udpe_crc16(const uint8_t *data, size_t n) {
    uint16_t crc = 0xFFFF;
    for (size_t i = 0; i < n; i++) {
        crc ^= (uint16_t)data[i] << 8;
        for (int k = 0; k < 8; k++) crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
    }
    return crc;
}

size_t udpe_cobs_encode(const uint8_t *in, size_t n, uint8_t *out) {
    size_t o = 1, code_i = 0;
    uint8_t code = 1;
    for (size_t i = 0; i < n; i++) {
        if (in[i] == 0) {
            out[code_i] = code; code_i = o++; code = 1;
        } else {
            out[o++] = in[i];
            if (++code == 0xFF) { out[code_i] = code; code_i = o++; code = 1; }
        }
    }
    out[code_i] = code;
    return o;
}

int udpe_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap) {
    size_t i = 0, o = 0;
    while (i < n) {
        uint8_t code = in[i];
        if (code == 0 || i + code > n) return UDPE_ERR_COBS;
        for (size_t k = 1; k < code; k++) { if (o >= cap) return UDPE_ERR_SPACE; out[o++] = in[i + k]; }
        i += code;
        if (code != 0xFF && i < n) { if (o >= cap) return UDPE_ERR_SPACE; out[o++] = 0; }
    }
    return (int)o;
}

static void put16(uint8_t *b, uint16_t v) { b[0] = (uint8_t)v; b[1] = (uint8_t)(v >> 8); }
static void put32(uint8_t *b, uint32_t v) { for (int i = 0; i < 4; i++) b[i] = (uint8_t)(v >> (8 * i)); }
static void put64(uint8_t *b, uint64_t v) { for (int i = 0; i < 8; i++) b[i] = (uint8_t)(v >> (8 * i)); }
static uint16_t get16(const uint8_t *b) { return (uint16_t)(b[0] | (b[1] << 8)); }
static uint32_t get32(const uint8_t *b) { return (uint32_t)b[0] | ((uint32_t)b[1] << 8) | ((uint32_t)b[2] << 16) | ((uint32_t)b[3] << 24); }
static uint64_t get64(const uint8_t *b) { uint64_t v = 0; for (int i = 7; i >= 0; i--) v = (v << 8) | b[i]; return v; }

static size_t put_imu(uint8_t *b, const udpe_imu_t *m, uint8_t flags) {
    size_t o = 0;
    for (int i = 0; i < 4; i++, o += 2) put16(b + o, (uint16_t)m->q[i]);
    for (int i = 0; i < 3; i++, o += 2) put16(b + o, (uint16_t)m->acc[i]);
    if (flags & UDPE_FLAG_RAW_IMU) {
        for (int i = 0; i < 3; i++, o += 2) put16(b + o, (uint16_t)m->raw_acc[i]);
        for (int i = 0; i < 3; i++, o += 2) put16(b + o, (uint16_t)m->gyro[i]);
    }
    return o;
}

static size_t put_uwb(uint8_t *b, const udpe_uwb_t *u) {
    b[0] = u->responder; put16(b + 1, u->distance_mm); b[3] = u->quality; b[4] = (uint8_t)u->rssi; b[5] = u->flags;
    return 6;
}

size_t udpe_encode(const udpe_packet_t *p, uint8_t *out, size_t cap) {
    uint8_t raw[UDPE_MAX_PACKET];
    size_t n = UDPE_HEADER_SIZE;
    raw[0] = UDPE_VERSION; raw[1] = p->h.type; raw[2] = p->h.tag; raw[3] = p->h.flags;
    put16(raw + 4, p->h.seq); put32(raw + 6, p->h.t_us);
    switch (p->h.type) {
    case UDPE_IMU: n += put_imu(raw + n, &p->imu, p->h.flags); break;
    case UDPE_UWB: n += put_uwb(raw + n, &p->uwb); break;
    case UDPE_HELLO:
        raw[n++] = p->hello.role; memcpy(raw + n, p->hello.fw, 3); n += 3;
        put16(raw + n, p->hello.caps); put16(raw + n + 2, p->hello.imu_rate); put16(raw + n + 4, p->hello.uwb_rate);
        put32(raw + n + 6, p->hello.uid); n += 10; break;
    case UDPE_STATUS:
        put16(raw + n, p->status.battery_mv); raw[n + 2] = p->status.battery_pct; raw[n + 3] = (uint8_t)p->status.temp_c;
        put16(raw + n + 4, p->status.error_flags); put16(raw + n + 6, p->status.rx_dropped); n += 8; break;
    case UDPE_TIME_SYNC: put64(raw + n, (uint64_t)p->sync.tc1); put64(raw + n + 8, (uint64_t)p->sync.ts1); n += 16; break;
    case UDPE_BATCH:
        if (p->batch.count == 0 || p->batch.count > UDPE_MAX_BATCH) return 0; /* 1..16 samples (PROTOCOL.md §3) */
        raw[n++] = p->batch.count;
        for (int i = 0; i < p->batch.count; i++) {
            const udpe_sample_t *s = &p->batch.s[i];
            if (n + 4 + 26 > UDPE_MAX_PACKET - 2) return 0;
            raw[n] = s->type; raw[n + 1] = s->flags; put16(raw + n + 2, s->dt_us); n += 4;
            if (s->type == UDPE_IMU) n += put_imu(raw + n, &s->imu, s->flags);
            else if (s->type == UDPE_UWB) n += put_uwb(raw + n, &s->uwb);
            else return 0;
        }
        break;
    default: return 0;
    }
    put16(raw + n, udpe_crc16(raw, n));
    n += 2;
    if (cap < n + n / 254 + 2) return 0;
    size_t m = udpe_cobs_encode(raw, n, out);
    out[m++] = 0;
    return m;
}

static size_t get_imu(const uint8_t *b, udpe_imu_t *m, uint8_t flags) {
    size_t o = 0;
    for (int i = 0; i < 4; i++, o += 2) m->q[i] = (int16_t)get16(b + o);
    for (int i = 0; i < 3; i++, o += 2) m->acc[i] = (int16_t)get16(b + o);
    if (flags & UDPE_FLAG_RAW_IMU) {
        for (int i = 0; i < 3; i++, o += 2) m->raw_acc[i] = (int16_t)get16(b + o);
        for (int i = 0; i < 3; i++, o += 2) m->gyro[i] = (int16_t)get16(b + o);
    }
    return o;
}

static size_t get_uwb(const uint8_t *b, udpe_uwb_t *u) {
    u->responder = b[0]; u->distance_mm = get16(b + 1); u->quality = b[3]; u->rssi = (int8_t)b[4]; u->flags = b[5];
    return 6;
}

int udpe_parse(const uint8_t *raw, size_t n, udpe_packet_t *p) {
    if (n < UDPE_HEADER_SIZE + 2) return UDPE_ERR_SHORT;
    if (udpe_crc16(raw, n - 2) != get16(raw + n - 2)) return UDPE_ERR_CRC;
    memset(p, 0, sizeof *p);
    p->h.version = raw[0]; p->h.type = raw[1]; p->h.tag = raw[2]; p->h.flags = raw[3];
    p->h.seq = get16(raw + 4); p->h.t_us = get32(raw + 6);
    if (p->h.version != UDPE_VERSION) return UDPE_ERR_VERSION;
    const uint8_t *b = raw + UDPE_HEADER_SIZE;
    size_t len = n - UDPE_HEADER_SIZE - 2, o = 0;
    switch (p->h.type) {
    case UDPE_IMU:
        if (len != ((p->h.flags & UDPE_FLAG_RAW_IMU) ? 26u : 14u)) return UDPE_ERR_LENGTH;
        get_imu(b, &p->imu, p->h.flags); return UDPE_OK;
    case UDPE_UWB: if (len != 6) return UDPE_ERR_LENGTH; get_uwb(b, &p->uwb); return UDPE_OK;
    case UDPE_HELLO:
        if (len != 14) return UDPE_ERR_LENGTH;
        p->hello.role = b[0]; memcpy(p->hello.fw, b + 1, 3); p->hello.caps = get16(b + 4);
        p->hello.imu_rate = get16(b + 6); p->hello.uwb_rate = get16(b + 8); p->hello.uid = get32(b + 10); return UDPE_OK;
    case UDPE_STATUS:
        if (len != 8) return UDPE_ERR_LENGTH;
        p->status.battery_mv = get16(b); p->status.battery_pct = b[2]; p->status.temp_c = (int8_t)b[3];
        p->status.error_flags = get16(b + 4); p->status.rx_dropped = get16(b + 6); return UDPE_OK;
    case UDPE_TIME_SYNC:
        if (len != 16) return UDPE_ERR_LENGTH;
        p->sync.tc1 = (int64_t)get64(b); p->sync.ts1 = (int64_t)get64(b + 8); return UDPE_OK;
    case UDPE_BATCH:
        if (len < 1 || b[0] == 0 || b[0] > UDPE_MAX_BATCH) return UDPE_ERR_LENGTH; /* 1..16 samples */
        p->batch.count = b[0]; o = 1;
        for (int i = 0; i < p->batch.count; i++) {
            udpe_sample_t *s = &p->batch.s[i];
            if (o + 4 > len) return UDPE_ERR_LENGTH;
            s->type = b[o]; s->flags = b[o + 1]; s->dt_us = get16(b + o + 2); o += 4;
            size_t need = s->type == UDPE_IMU ? ((s->flags & UDPE_FLAG_RAW_IMU) ? 26u : 14u) : s->type == UDPE_UWB ? 6u : 0u;
            if (need == 0) return UDPE_ERR_TYPE;
            if (o + need > len) return UDPE_ERR_LENGTH;
            if (s->type == UDPE_IMU) get_imu(b + o, &s->imu, s->flags); else get_uwb(b + o, &s->uwb);
            o += need;
        }
        return o == len ? UDPE_OK : UDPE_ERR_LENGTH;
    default: return UDPE_ERR_TYPE;
    }
}

void udpe_decoder_init(udpe_decoder_t *d) { memset(d, 0, sizeof *d); }

int udpe_decoder_feed(udpe_decoder_t *d, uint8_t byte, udpe_packet_t *out) {
    if (byte != 0) {
        if (d->len >= sizeof d->buf) { d->overflow = 1; d->len = 0; }
        if (!d->overflow) d->buf[d->len++] = byte;
        return 0;
    }
    if (d->overflow) { d->overflow = 0; d->len = 0; d->bad_frames++; return 0; }
    if (d->len == 0) return 0;
    uint8_t raw[UDPE_MAX_FRAME];
    int n = udpe_cobs_decode(d->buf, d->len, raw, sizeof raw);
    d->len = 0;
    if (n < 0) { d->bad_frames++; return 0; }
    int r = udpe_parse(raw, (size_t)n, out);
    if (r == UDPE_ERR_CRC) { d->bad_crc++; return 0; }
    if (r != UDPE_OK) { d->bad_frames++; return 0; }
    d->packets++;
    return 1;
}
