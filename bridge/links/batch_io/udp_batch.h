/* A link's UDP datagrams in one call a tick (bridge/links/udp.py): the per-datagram loop in C.
 *
 * Addresses are IPv4, address and port in network byte order as the kernel holds them.
 * Neither call blocks: sends use MSG_DONTWAIT, reads poll with a zero timeout. */
#ifndef MS_UDP_BATCH_H
#define MS_UDP_BATCH_H

#include <stdint.h>

#define MSIO_MAX_DATAGRAM 65507
/* Datagrams a sendmmsg: as cheap a datagram as 250 in one call (3.0 vs 2.9-3.0 us on loopback,
 * measured here), and each item's stamp (that of its call's return) at most 32 datagrams late. */
#define MSIO_SEND_BATCH 32
#define MSIO_RECV_BATCH 64               /* datagrams a recvmmsg */

/* Send item k, the bytes buf[off[k] .. off[k] + len[k]), from socket fds[k] to ip[k]:port[k].
 * err[k] is 0, or the errno of a send the kernel refused. Returns the number sent.  Items in a
 * row from one socket go out by sendmmsg(2), MSIO_SEND_BATCH a call (a quarter cheaper a
 * datagram than a sendto each, measured here); the item a sendmmsg stops at is sent alone,
 * for its errno, and the rest go on.  A run of one item (a socket of one vehicle) goes by sendto.
 * sent_at (NULL: not kept): item k's time on CLOCK_MONOTONIC [s] once the kernel had it, the
 * return of its sendmmsg (its pose-to-link latency ends there, not at the end of the tick's
 * sends). */
int msio_send(int n, const int *fds, const uint32_t *ip, const uint16_t *port,
              const uint8_t *buf, const uint32_t *off, const uint32_t *len, int32_t *err, double *sent_at);

/* Read what waits on a link's sockets into buf (cap bytes): first each of the nshared shared
 * sockets shared_fd[s] (socket index shared_index[s], many vehicles' datagrams told apart by their
 * source) by recvmmsg(2), at most quota[s] datagrams from it (a flood cannot hold the caller), then,
 * if epfd >= 0, the sockets registered (EPOLLIN, level-triggered, data.fd their fd) with the epoll
 * instance epfd: one from each ready socket a round, at most `rounds` rounds; a round costs the
 * ready sockets, not all of them.  At most max_items in all, and while buf has room for a datagram
 * of MSIO_MAX_DATAGRAM bytes (a recvmmsg of m datagrams needs room for m of them: no datagram is
 * ever cut).  Item k came on the socket of index who[k] (index_of_fd[fd] for an epoll socket,
 * fd < nfd), its bytes are buf[off[k] .. off[k] + len[k]), from ip[k]:port[k]; each socket's in the
 * order they arrived.  ICMP errors of earlier sends (ECONNREFUSED) are skipped.  Returns the item
 * count, or -(1 + i) where the socket of index i failed with the errno put in *failure (the items
 * read until then are lost). */
int msio_recv(int nshared, const int *shared_fd, const int32_t *shared_index, const int32_t *quota, int epfd,
              const int32_t *index_of_fd, int nfd, int rounds, uint8_t *buf, uint32_t cap, int max_items,
              int32_t *who, uint32_t *off, uint32_t *len, uint32_t *ip, uint16_t *port, int32_t *failure);

/* msio_recv of the epoll sockets alone (no shared socket). */
int msio_recv_epoll(int epfd, const int32_t *index_of_fd, int nfd, int rounds, uint8_t *buf, uint32_t cap,
                    int max_items, int32_t *who, uint32_t *off, uint32_t *len, uint32_t *ip, uint16_t *port,
                    int32_t *failure);

/* The kernel's count of datagrams each of the n sockets dropped on a full receive buffer
 * (Linux SO_MEMINFO, SK_MEMINFO_DROPS) into drops[k]; a socket whose count cannot be read keeps
 * drops[k] as it was.  Returns the sockets read. */
int msio_drops(int n, const int *fds, uint32_t *drops);

/* Write item k, the bytes buf[off[k] .. off[k] + len[k]), whole to file fds[k] (retrying short writes
 * and EINTR), in order; a flight log's buffers in one call.  Returns n, or -(1 + k) where item k
 * failed with the errno put in *failure (the items after it are not written). */
int msio_write_many(int n, const int *fds, const uint8_t *buf, const uint64_t *off, const uint64_t *len,
                    int32_t *failure);

/* A tick's tlog records of k vehicles back to back into dst: vehicle j's are the stamp (stamp_len
 * bytes) + its log frame data[off[2j + 1] .. + len[2j + 1]), then the stamp + each of its
 * cmd_count[j] command frames (the next ones of cmd: frame c is cmd[cmd_off[c] .. + cmd_len[c]),
 * in order), then the stamp + its setpoint data[off[2j] .. + len[2j]); end[j] is where vehicle j's
 * records end in dst.  Returns the bytes written (dst has room for them all). */
uint64_t msio_records(int k, const uint8_t *stamp, int stamp_len, const uint8_t *data, const int64_t *off,
                      const int64_t *len, const int64_t *cmd_count, const uint8_t *cmd, const int64_t *cmd_off,
                      const int64_t *cmd_len, uint8_t *dst, int64_t *end);

/* k tlog records back to back into dst: record j is the stamp (stamp_len bytes) + the frame
 * data[off[j] .. + len[j]); end[j] is where record j ends in dst.  Returns the bytes written
 * (dst has room for them all). */
uint64_t msio_stamped(int64_t k, const uint8_t *stamp, int stamp_len, const uint8_t *data, const int64_t *off,
                      const int64_t *len, uint8_t *dst, int64_t *end);

/* The n pieces src[off[j] .. + len[j]) back to back into dst, in order (a flight log's records
 * sorted by file).  Returns the bytes written. */
uint64_t msio_gather(int64_t n, const uint8_t *src, const int64_t *off, const int64_t *len, uint8_t *dst);

#endif
