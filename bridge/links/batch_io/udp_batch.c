/* See udp_batch.h. */
#define _GNU_SOURCE
#include "udp_batch.h"

#include <errno.h>
#include <netinet/in.h>
#include <stdlib.h>
#include <string.h>
#include <sys/epoll.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

/* CLOCK_MONOTONIC [s]: Python's time.monotonic(). */
static double monotonic_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* One item alone: sendto, retried on EINTR; its errno or 0. */
static int32_t send_one(int fd, const struct sockaddr_in *to, const void *data, size_t n)
{
    ssize_t r;
    do {
        r = sendto(fd, data, n, MSG_DONTWAIT, (const struct sockaddr *)to, sizeof *to);
    } while (r < 0 && errno == EINTR);
    return r < 0 ? errno : 0;
}

int msio_send(int n, const int *fds, const uint32_t *ip, const uint16_t *port,
              const uint8_t *buf, const uint32_t *off, const uint32_t *len, int32_t *err, double *sent_at)
{
    struct sockaddr_in to[MSIO_SEND_BATCH];
    struct iovec iov[MSIO_SEND_BATCH];
    struct mmsghdr msg[MSIO_SEND_BATCH];
    int sent = 0;
    int k = 0;
    while (k < n) {
        int m = 0;                         /* the run of items from fds[k], at most a batch */
        while (k + m < n && m < MSIO_SEND_BATCH && fds[k + m] == fds[k]) {
            memset(&to[m], 0, sizeof to[m]);
            to[m].sin_family = AF_INET;
            to[m].sin_addr.s_addr = ip[k + m];
            to[m].sin_port = port[k + m];
            iov[m].iov_base = (void *)(buf + off[k + m]);
            iov[m].iov_len = len[k + m];
            memset(&msg[m], 0, sizeof msg[m]);
            msg[m].msg_hdr.msg_name = &to[m];
            msg[m].msg_hdr.msg_namelen = sizeof to[m];
            msg[m].msg_hdr.msg_iov = &iov[m];
            msg[m].msg_hdr.msg_iovlen = 1;
            ++m;
        }
        if (m == 1) {                      /* a run of one (a socket a vehicle): sendto, a little cheaper */
            err[k] = send_one(fds[k], &to[0], iov[0].iov_base, iov[0].iov_len);
            if (sent_at)
                sent_at[k] = monotonic_s();
            sent += err[k] == 0;
            k += 1;
            continue;
        }
        int r;
        do {
            r = sendmmsg(fds[k], msg, (unsigned)m, MSG_DONTWAIT);
        } while (r < 0 && errno == EINTR);
        if (r < 0)
            r = 0;                         /* the first item failed: sent alone below */
        double now = sent_at ? monotonic_s() : 0.0;
        for (int j = 0; j < r; ++j) {
            err[k + j] = 0;
            if (sent_at)
                sent_at[k + j] = now;
        }
        sent += r;
        k += r;
        if (r < m) {                       /* the item it stopped at, alone: its errno */
            err[k] = send_one(fds[k], &to[r], iov[r].iov_base, iov[r].iov_len);
            if (sent_at)
                sent_at[k] = monotonic_s();
            sent += err[k] == 0;
            k += 1;
        }
    }
    return sent;
}

/* The datagrams waiting on one socket by recvmmsg(2), at most `quota`, appended to the items:
 * each call reads into slots of MSIO_MAX_DATAGRAM bytes at buf + *used (no datagram is cut),
 * then moves each down to follow the one before (slot j starts at or after where item j goes:
 * every item is at most a slot long, so no item overwrites one not yet moved).  Returns 0, or
 * the errno of a failed read. */
static int32_t recv_burst(int fd, int32_t index, int quota, uint8_t *buf, uint32_t cap, uint32_t *used,
                          int *items, int max_items, int32_t *who, uint32_t *off, uint32_t *len,
                          uint32_t *ip, uint16_t *port)
{
    struct sockaddr_in from[MSIO_RECV_BATCH];
    struct iovec iov[MSIO_RECV_BATCH];
    struct mmsghdr msg[MSIO_RECV_BATCH];
    int taken = 0;
    int refused = 0;                       /* ICMP errors of earlier sends reported (each once) */
    while (taken < quota) {
        int m = quota - taken;
        if (m > MSIO_RECV_BATCH)
            m = MSIO_RECV_BATCH;
        if (m > max_items - *items)
            m = max_items - *items;
        if ((uint32_t)m > (cap - *used) / MSIO_MAX_DATAGRAM)
            m = (int)((cap - *used) / MSIO_MAX_DATAGRAM);
        if (m <= 0)
            return 0;                      /* full: the rest waits for the next call */
        for (int j = 0; j < m; ++j) {
            iov[j].iov_base = buf + *used + (size_t)j * MSIO_MAX_DATAGRAM;
            iov[j].iov_len = MSIO_MAX_DATAGRAM;
            memset(&msg[j], 0, sizeof msg[j]);
            msg[j].msg_hdr.msg_name = &from[j];
            msg[j].msg_hdr.msg_namelen = sizeof from[j];
            msg[j].msg_hdr.msg_iov = &iov[j];
            msg[j].msg_hdr.msg_iovlen = 1;
        }
        int r = recvmmsg(fd, msg, (unsigned)m, MSG_DONTWAIT, NULL);
        if (r < 0) {
            if (errno == EINTR || (errno == ECONNREFUSED && ++refused < MSIO_RECV_BATCH))
                continue;
            if (errno == EAGAIN || errno == EWOULDBLOCK || errno == ECONNREFUSED)
                return 0;
            return errno;
        }
        for (int j = 0; j < r; ++j) {
            uint32_t n = msg[j].msg_len;
            memmove(buf + *used, iov[j].iov_base, n);
            who[*items] = index;
            off[*items] = *used;
            len[*items] = n;
            int v4 = from[j].sin_family == AF_INET && msg[j].msg_hdr.msg_namelen >= sizeof from[j];
            ip[*items] = v4 ? from[j].sin_addr.s_addr : 0;
            port[*items] = v4 ? from[j].sin_port : 0;
            *used += n;
            ++*items;
        }
        taken += r;
        if (r < m)
            return 0;                      /* nothing more waits */
    }
    return 0;
}

int msio_recv(int nshared, const int *shared_fd, const int32_t *shared_index, const int32_t *quota, int epfd,
              const int32_t *index_of_fd, int nfd, int rounds, uint8_t *buf, uint32_t cap, int max_items,
              int32_t *who, uint32_t *off, uint32_t *len, uint32_t *ip, uint16_t *port, int32_t *failure)
{
    enum { EVENTS = 256 };
    struct epoll_event ev[EVENTS];
    int items = 0;
    uint32_t used = 0;
    for (int s = 0; s < nshared; ++s) {
        int32_t e = recv_burst(shared_fd[s], shared_index[s], quota[s], buf, cap, &used, &items, max_items,
                               who, off, len, ip, port);
        if (e) {
            *failure = e;
            return -(1 + shared_index[s]);
        }
    }
    for (int round = 0; epfd >= 0 && round < rounds; ++round) {
        int ready = epoll_wait(epfd, ev, EVENTS, 0);
        if (ready < 0) {
            if (errno == EINTR)
                continue;
            *failure = errno;
            return -1;
        }
        int got = 0;
        for (int e = 0; e < ready; ++e) {
            if (items >= max_items || cap - used < MSIO_MAX_DATAGRAM)
                return items;                   /* full: the rest waits for the next call */
            int fd = ev[e].data.fd;
            int index = fd >= 0 && fd < nfd ? index_of_fd[fd] : -1;
            if (index < 0)
                continue;
            struct sockaddr_in from;
            socklen_t from_len = sizeof from;
            ssize_t r = recvfrom(fd, buf + used, cap - used, MSG_DONTWAIT, (struct sockaddr *)&from, &from_len);
            if (r < 0) {
                if (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR || errno == ECONNREFUSED)
                    continue;
                *failure = errno;
                return -(1 + index);
            }
            who[items] = index;
            off[items] = used;
            len[items] = (uint32_t)r;
            ip[items] = from.sin_family == AF_INET ? from.sin_addr.s_addr : 0;
            port[items] = from.sin_family == AF_INET ? from.sin_port : 0;
            used += (uint32_t)r;
            ++items;
            ++got;
        }
        if (got == 0)
            break;
    }
    return items;
}

int msio_recv_epoll(int epfd, const int32_t *index_of_fd, int nfd, int rounds, uint8_t *buf, uint32_t cap,
                    int max_items, int32_t *who, uint32_t *off, uint32_t *len, uint32_t *ip, uint16_t *port,
                    int32_t *failure)
{
    return msio_recv(0, NULL, NULL, NULL, epfd, index_of_fd, nfd, rounds, buf, cap, max_items, who, off, len, ip,
                     port, failure);
}

int msio_write_many(int n, const int *fds, const uint8_t *buf, const uint64_t *off, const uint64_t *len,
                    int32_t *failure)
{
    for (int k = 0; k < n; ++k) {
        const uint8_t *p = buf + off[k];
        uint64_t left = len[k];
        while (left > 0) {
            ssize_t r = write(fds[k], p, (size_t)left);
            if (r < 0) {
                if (errno == EINTR)
                    continue;
                *failure = errno;
                return -(1 + k);
            }
            p += r;
            left -= (uint64_t)r;
        }
    }
    return n;
}

#ifndef SO_MEMINFO
#define SO_MEMINFO 55                   /* Linux asm-generic/socket.h */
#endif
#define MEMINFO_VARS 9                  /* SK_MEMINFO_VARS of linux/sock_diag.h */
#define MEMINFO_DROPS 8                 /* SK_MEMINFO_DROPS */

int msio_drops(int n, const int *fds, uint32_t *drops)
{
    int read = 0;
    for (int k = 0; k < n; ++k) {
        uint32_t info[MEMINFO_VARS];
        socklen_t size = sizeof info;
        if (getsockopt(fds[k], SOL_SOCKET, SO_MEMINFO, info, &size) == 0 && size >= sizeof info) {
            drops[k] = info[MEMINFO_DROPS];
            ++read;
        }
    }
    return read;
}

uint64_t msio_records(int k, const uint8_t *stamp, int stamp_len, const uint8_t *data, const int64_t *off,
                      const int64_t *len, const int64_t *cmd_count, const uint8_t *cmd, const int64_t *cmd_off,
                      const int64_t *cmd_len, uint8_t *dst, int64_t *end)
{
    uint8_t *p = dst;
    int64_t c = 0;                       /* the next command frame */
    for (int j = 0; j < k; ++j) {
        memcpy(p, stamp, (size_t)stamp_len);
        p += stamp_len;
        memcpy(p, data + off[2 * j + 1], (size_t)len[2 * j + 1]);
        p += len[2 * j + 1];
        for (int64_t m = 0; m < cmd_count[j]; ++m, ++c) {
            memcpy(p, stamp, (size_t)stamp_len);
            p += stamp_len;
            memcpy(p, cmd + cmd_off[c], (size_t)cmd_len[c]);
            p += cmd_len[c];
        }
        memcpy(p, stamp, (size_t)stamp_len);
        p += stamp_len;
        memcpy(p, data + off[2 * j], (size_t)len[2 * j]);
        p += len[2 * j];
        end[j] = (int64_t)(p - dst);
    }
    return (uint64_t)(p - dst);
}

uint64_t msio_stamped(int64_t k, const uint8_t *stamp, int stamp_len, const uint8_t *data, const int64_t *off,
                      const int64_t *len, uint8_t *dst, int64_t *end)
{
    uint8_t *p = dst;
    for (int64_t j = 0; j < k; ++j) {
        memcpy(p, stamp, (size_t)stamp_len);
        p += stamp_len;
        memcpy(p, data + off[j], (size_t)len[j]);
        p += len[j];
        end[j] = (int64_t)(p - dst);
    }
    return (uint64_t)(p - dst);
}

uint64_t msio_gather(int64_t n, const uint8_t *src, const int64_t *off, const int64_t *len, uint8_t *dst)
{
    uint8_t *p = dst;
    for (int64_t j = 0; j < n; ++j) {
        memcpy(p, src + off[j], (size_t)len[j]);
        p += len[j];
    }
    return (uint64_t)(p - dst);
}
