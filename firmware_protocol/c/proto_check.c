/* Test driver: `proto_check decode FILE` prints the canonical fields of each vector's frame;
 * `proto_check encode FILE` encodes each vector's canonical fields and prints the frame hex;
 * `proto_check stream FILE` feeds FILE's raw bytes through one decoder, prints each packet it yields and then
 * "COUNTS packets bad_crc bad_frames" (a byte stream from the wire, corrupt parts and all).
 * Vector lines: "<frame hex> | <canonical fields>". */
#define _POSIX_C_SOURCE 200809L /* strtok_r under -std=c99 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "udpe_proto.h"

static void print_imu(const udpe_imu_t *m, uint8_t flags) {
    printf(" %d %d %d %d %d %d %d", m->q[0], m->q[1], m->q[2], m->q[3], m->acc[0], m->acc[1], m->acc[2]);
    if (flags & UDPE_FLAG_RAW_IMU)
        printf(" %d %d %d %d %d %d", m->raw_acc[0], m->raw_acc[1], m->raw_acc[2], m->gyro[0], m->gyro[1], m->gyro[2]);
}
static void print_uwb(const udpe_uwb_t *u) { printf(" %u %u %u %d %u", u->responder, u->distance_mm, u->quality, u->rssi, u->flags); }

static void print_packet(const udpe_packet_t *p) {
    static const char *names[] = {"?", "HELLO", "IMU", "UWB", "BATCH", "STATUS", "TSYNC"};
    printf("%s %u %u %lu %u", names[p->h.type], p->h.tag, p->h.seq, (unsigned long)p->h.t_us, p->h.flags);
    switch (p->h.type) {
    case UDPE_IMU: print_imu(&p->imu, p->h.flags); break;
    case UDPE_UWB: print_uwb(&p->uwb); break;
    case UDPE_HELLO: printf(" %u %u %u %u %u %u %u %lu", p->hello.role, p->hello.fw[0], p->hello.fw[1], p->hello.fw[2],
                            p->hello.caps, p->hello.imu_rate, p->hello.uwb_rate, (unsigned long)p->hello.uid); break;
    case UDPE_STATUS: printf(" %u %u %d %u %u", p->status.battery_mv, p->status.battery_pct, p->status.temp_c,
                             p->status.error_flags, p->status.rx_dropped); break;
    case UDPE_TIME_SYNC: printf(" %lld %lld", (long long)p->sync.tc1, (long long)p->sync.ts1); break;
    case UDPE_BATCH:
        printf(" %u", p->batch.count);
        for (int i = 0; i < p->batch.count; i++) {
            const udpe_sample_t *s = &p->batch.s[i];
            printf(" %u %u %u", s->type, s->flags, s->dt_us);
            if (s->type == UDPE_IMU) print_imu(&s->imu, s->flags); else print_uwb(&s->uwb);
        }
        break;
    }
    printf("\n");
}

static char *tok(char **s) { return strtok_r(NULL, " \n", s); }
static long num(char **s) { char *t = tok(s); if (!t) { fprintf(stderr, "missing field\n"); exit(2); } return strtol(t, NULL, 10); }
static void read_imu(char **s, udpe_imu_t *m, uint8_t flags) {
    for (int i = 0; i < 4; i++) m->q[i] = (int16_t)num(s);
    for (int i = 0; i < 3; i++) m->acc[i] = (int16_t)num(s);
    if (flags & UDPE_FLAG_RAW_IMU) { for (int i = 0; i < 3; i++) m->raw_acc[i] = (int16_t)num(s); for (int i = 0; i < 3; i++) m->gyro[i] = (int16_t)num(s); }
}
static void read_uwb(char **s, udpe_uwb_t *u) {
    u->responder = (uint8_t)num(s); u->distance_mm = (uint16_t)num(s); u->quality = (uint8_t)num(s); u->rssi = (int8_t)num(s); u->flags = (uint8_t)num(s);
}

static int stream(FILE *f) {
    udpe_decoder_t d; udpe_packet_t p; int ch;
    udpe_decoder_init(&d);
    while ((ch = fgetc(f)) != EOF)
        if (udpe_decoder_feed(&d, (uint8_t)ch, &p)) print_packet(&p);
    printf("COUNTS %u %u %u\n", d.packets, d.bad_crc, d.bad_frames);
    return 0;
}

int main(int argc, char **argv) {
    if (argc != 3) { fprintf(stderr, "usage: proto_check decode|encode|stream FILE\n"); return 2; }
    FILE *f = fopen(argv[2], strcmp(argv[1], "stream") == 0 ? "rb" : "r");
    if (!f) { perror(argv[2]); return 2; }
    if (strcmp(argv[1], "stream") == 0) { int rc = stream(f); fclose(f); return rc; }
    static char line[8192];
    int encode = strcmp(argv[1], "encode") == 0;
    while (fgets(line, sizeof line, f)) {
        if (line[0] == '#') continue;
        char *bar = strchr(line, '|');
        if (!bar) continue;
        *bar = 0;
        if (!encode) {
            udpe_decoder_t d; udpe_packet_t p; int got = 0;
            udpe_decoder_init(&d);
            for (char *h = line; h[0] && h[1] && h[0] != ' '; h += 2) {
                unsigned v; sscanf(h, "%2x", &v);
                got += udpe_decoder_feed(&d, (uint8_t)v, &p);
            }
            if (got != 1) { printf("ERROR decoded %d packets\n", got); continue; }
            print_packet(&p);
        } else {
            udpe_packet_t p; memset(&p, 0, sizeof p);
            char *save = NULL, *kind = strtok_r(bar + 1, " \n", &save);
            const char *names[] = {"?", "HELLO", "IMU", "UWB", "BATCH", "STATUS", "TSYNC"};
            for (int i = 1; i < 7; i++) if (strcmp(kind, names[i]) == 0) p.h.type = (uint8_t)i;
            p.h.tag = (uint8_t)num(&save); p.h.seq = (uint16_t)num(&save); p.h.t_us = (uint32_t)strtoul(tok(&save), NULL, 10);
            p.h.flags = (uint8_t)num(&save);
            switch (p.h.type) {
            case UDPE_IMU: read_imu(&save, &p.imu, p.h.flags); break;
            case UDPE_UWB: read_uwb(&save, &p.uwb); break;
            case UDPE_HELLO: p.hello.role = (uint8_t)num(&save); for (int i = 0; i < 3; i++) p.hello.fw[i] = (uint8_t)num(&save);
                p.hello.caps = (uint16_t)num(&save); p.hello.imu_rate = (uint16_t)num(&save); p.hello.uwb_rate = (uint16_t)num(&save);
                p.hello.uid = (uint32_t)strtoul(tok(&save), NULL, 10); break;
            case UDPE_STATUS: p.status.battery_mv = (uint16_t)num(&save); p.status.battery_pct = (uint8_t)num(&save);
                p.status.temp_c = (int8_t)num(&save); p.status.error_flags = (uint16_t)num(&save); p.status.rx_dropped = (uint16_t)num(&save); break;
            case UDPE_TIME_SYNC: p.sync.tc1 = strtoll(tok(&save), NULL, 10); p.sync.ts1 = strtoll(tok(&save), NULL, 10); break;
            case UDPE_BATCH:
                p.batch.count = (uint8_t)num(&save);
                for (int i = 0; i < p.batch.count && i < UDPE_MAX_BATCH; i++) {
                    udpe_sample_t *s = &p.batch.s[i];
                    s->type = (uint8_t)num(&save); s->flags = (uint8_t)num(&save); s->dt_us = (uint16_t)num(&save);
                    if (s->type == UDPE_IMU) read_imu(&save, &s->imu, s->flags); else read_uwb(&save, &s->uwb);
                }
                break;
            default: printf("ERROR unknown kind\n"); continue;
            }
            uint8_t out[UDPE_MAX_FRAME + 1];
            size_t n = udpe_encode(&p, out, sizeof out);
            if (n == 0) { printf("ERROR encode\n"); continue; }
            for (size_t i = 0; i < n; i++) printf("%02x", out[i]);
            printf("\n");
        }
    }
    fclose(f);
    return 0;
}
