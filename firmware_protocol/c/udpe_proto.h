/* udp-edge tag protocol v1: C99 reference encoder/decoder for tag firmware.
 * No malloc, no dependencies beyond <stdint.h>/<stddef.h>/<string.h>. See ../PROTOCOL.md. */
#ifndef UDPE_PROTO_H
#define UDPE_PROTO_H
#include <stddef.h>
#include <stdint.h>

#define UDPE_VERSION 1
#define UDPE_HEADER_SIZE 10
#define UDPE_MAX_PACKET 512
#define UDPE_MAX_FRAME (UDPE_MAX_PACKET + UDPE_MAX_PACKET / 254 + 2)
#define UDPE_MAX_BATCH 16

enum { UDPE_HELLO = 1, UDPE_IMU = 2, UDPE_UWB = 3, UDPE_BATCH = 4, UDPE_STATUS = 5, UDPE_TIME_SYNC = 6 };
enum { UDPE_FLAG_RAW_IMU = 1 };
enum { UDPE_OK = 0, UDPE_ERR_SHORT = -1, UDPE_ERR_CRC = -2, UDPE_ERR_VERSION = -3, UDPE_ERR_TYPE = -4,
       UDPE_ERR_LENGTH = -5, UDPE_ERR_COBS = -6, UDPE_ERR_SPACE = -7 };

typedef struct { uint8_t version, type, tag, flags; uint16_t seq; uint32_t t_us; } udpe_header_t;
typedef struct { int16_t q[4]; int16_t acc[3]; int16_t raw_acc[3]; int16_t gyro[3]; } udpe_imu_t;
typedef struct { uint8_t responder; uint16_t distance_mm; uint8_t quality; int8_t rssi; uint8_t flags; } udpe_uwb_t;
typedef struct { uint8_t role; uint8_t fw[3]; uint16_t caps, imu_rate, uwb_rate; uint32_t uid; } udpe_hello_t;
typedef struct { uint16_t battery_mv; uint8_t battery_pct; int8_t temp_c; uint16_t error_flags, rx_dropped; } udpe_status_t;
typedef struct { int64_t tc1, ts1; } udpe_timesync_t;
typedef struct { uint8_t type, flags; uint16_t dt_us; udpe_imu_t imu; udpe_uwb_t uwb; } udpe_sample_t;
typedef struct { uint8_t count; udpe_sample_t s[UDPE_MAX_BATCH]; } udpe_batch_t;

typedef struct {
    udpe_header_t h;
    udpe_imu_t imu;
    udpe_uwb_t uwb;
    udpe_hello_t hello;
    udpe_status_t status;
    udpe_timesync_t sync;
    udpe_batch_t batch;
} udpe_packet_t;

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, not reflected, xorout 0; "123456789" -> 0x29B1. */
uint16_t udpe_crc16(const uint8_t *data, size_t n);
size_t udpe_cobs_encode(const uint8_t *in, size_t n, uint8_t *out);
int udpe_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap);
/* Framed packet (COBS + 0x00) into out; returns its length, 0 if cap is too small or the packet invalid. */
size_t udpe_encode(const udpe_packet_t *p, uint8_t *out, size_t cap);
/* Parse one un-COBSed packet (header | payload | crc). */
int udpe_parse(const uint8_t *raw, size_t n, udpe_packet_t *p);

typedef struct {
    uint8_t buf[UDPE_MAX_FRAME];
    size_t len;
    int overflow;
    uint32_t packets, bad_crc, bad_frames;
} udpe_decoder_t;
void udpe_decoder_init(udpe_decoder_t *d);
/* Feed one byte; returns 1 and fills *out when a valid packet completes, else 0. */
int udpe_decoder_feed(udpe_decoder_t *d, uint8_t byte, udpe_packet_t *out);
#endif
