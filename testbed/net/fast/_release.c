/*
 * The compiled release path of the UDP relay: a native thread that sends admitted datagrams at
 * their egress times without the GIL.
 *
 * The Python link model (testbed/net/link.py) still decides each datagram's fate and its
 * scheduled egress time; the relay hands (deadline, socket, destination, bytes) to a Releaser.
 * Its thread sleeps on the earliest deadline (pthread_cond_timedwait: an absolute
 * CLOCK_REALTIME time, the clock time.time_ns and the kernel's SO_TIMESTAMPNS use), busy-waits
 * the last spin_ns before it (bounded to max_spin_share of each 100 ms window), and sends every
 * datagram then due with sendmmsg, one call per run of datagrams for the same socket. The actual
 * send time of each is kept with it; the reactor collects them (drain) for the packet log and the
 * link's counters, off the timing path. A Python thread holding the GIL (zenoh callbacks, the
 * packet-log writer, the reader itself) therefore no longer delays a send that is due.
 *
 * Payloads are not copied: the Releaser keeps a reference to each bytes object, whose buffer is
 * immutable, and reads it without the GIL. References are dropped only with the GIL (drain,
 * cancel, dealloc).
 *
 * Stream entries (the TCP relay's one-segment records) are written one send() each. A stream write
 * that is short or refused (the peer's window is full: EAGAIN) blocks that descriptor: the thread
 * writes nothing more to it and reports its later entries as SKIPPED, so the relay can take them
 * back (cancel), write the rest of the short one itself once the socket is writable, and unblock.
 * Bytes of one stream thus never go out of order.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <arpa/inet.h>
#include <errno.h>
#include <netinet/in.h>
#include <pthread.h>
#include <sched.h>
#include <stdint.h>
#include <string.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <time.h>

#define BATCH 64
#define WINDOW_NS 100000000LL
#define MAX_BLOCKED 256
/* result of a stream entry not written because an earlier write to its descriptor fell short */
#define SKIPPED (-1000000)

typedef struct {
    int64_t deadline;
    uint64_t seq;
    int fd;
    socklen_t alen;
    struct sockaddr_storage addr;
    const char *buf;
    Py_ssize_t len;
    PyObject *payload; /* owned */
    PyObject *owner;   /* owned */
    PyObject *item;    /* owned */
    int64_t t_out;
    int result; /* bytes sent, -errno, or SKIPPED */
    int stream;
} entry_t;

typedef struct {
    PyObject_HEAD
    pthread_mutex_t mu;
    pthread_cond_t cv;      /* wakes the thread: new head, stop */
    pthread_cond_t idle_cv; /* signalled when a batch in flight is done (cancel waits for it) */
    pthread_t thread;
    int started, stopping, sending;
    int64_t record_delay_ns; /* tests only: the thread waits this long between a batch's sends and their record */
    entry_t **heap;
    Py_ssize_t n, cap;
    entry_t **done;
    Py_ssize_t ndone, capdone;
    uint64_t seq;
    int64_t spin_ns, late_ns;
    double max_spin_share;
    int fifo_priority;
    int blocked[MAX_BLOCKED]; /* stream descriptors written short: nothing more goes to them */
    int nblocked;
    int ncpus;
    int cpus[64];
    /* outcomes and counters */
    int fifo_errno;     /* -1: not asked; 0: on; else errno */
    int affinity_errno; /* -1: not asked; 0: on; else errno */
    unsigned long long sent, send_errors, skipped, short_writes, late, sleeps, spins, spin_capped, batches, calls;
    /* entries handed over already later than late_ns past their deadline: the Python side's lateness,
       which no send can make up (a thread that held the GIL, a reactor that waited for a core) */
    unsigned long long pushed_late;
} Releaser;

/* A thread's scheduling, set by the thread itself as it starts (the release thread's and the TCP
 * reader's alike): timer slack 1 ns, the CPUs it may run on, SCHED_FIFO at ``prio``; each outcome
 * (0 or an errno) where the stats report it. */
static void apply_thread_policy(int ncpus, const int *cpus, int prio, int *affinity_errno, int *fifo_errno) {
    prctl(PR_SET_TIMERSLACK, 1UL, 0, 0, 0);
    if (ncpus > 0) {
        cpu_set_t set;
        CPU_ZERO(&set);
        for (int i = 0; i < ncpus; i++) CPU_SET(cpus[i], &set);
        *affinity_errno = pthread_setaffinity_np(pthread_self(), sizeof(set), &set);
    }
    if (prio > 0) {
        struct sched_param sp;
        memset(&sp, 0, sizeof(sp));
        sp.sched_priority = prio;
        *fifo_errno = pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp);
    }
}

/* ``cpus`` (None or a sequence of CPU numbers, at most 64) into ``out``/``n``; ``affinity_errno``
 * becomes -2 (asked, thread not started) when any is given. -1 with a Python error set. */
static int parse_cpus(PyObject *cpus, int *out, int *n, int *affinity_errno) {
    if (cpus == NULL || cpus == Py_None) return 0;
    PyObject *seq = PySequence_Fast(cpus, "cpus: a sequence of CPU numbers");
    if (seq == NULL) return -1;
    Py_ssize_t len = PySequence_Fast_GET_SIZE(seq);
    if (len > 64) {
        Py_DECREF(seq);
        PyErr_SetString(PyExc_ValueError, "cpus: at most 64");
        return -1;
    }
    for (Py_ssize_t i = 0; i < len; i++) {
        long c = PyLong_AsLong(PySequence_Fast_GET_ITEM(seq, i));
        if (c < 0 || c >= CPU_SETSIZE) {
            Py_DECREF(seq);
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "cpus: CPU numbers >= 0");
            return -1;
        }
        out[(*n)++] = (int)c;
    }
    Py_DECREF(seq);
    if (*n) *affinity_errno = -2;
    return 0;
}

static inline int64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static inline int before(const entry_t *a, const entry_t *b) {
    return a->deadline < b->deadline || (a->deadline == b->deadline && a->seq < b->seq);
}

static void heap_up(entry_t **h, Py_ssize_t i) {
    entry_t *e = h[i];
    while (i > 0) {
        Py_ssize_t p = (i - 1) / 2;
        if (!before(e, h[p])) break;
        h[i] = h[p];
        i = p;
    }
    h[i] = e;
}

static void heap_down(entry_t **h, Py_ssize_t n, Py_ssize_t i) {
    entry_t *e = h[i];
    for (;;) {
        Py_ssize_t c = 2 * i + 1;
        if (c >= n) break;
        if (c + 1 < n && before(h[c + 1], h[c])) c++;
        if (!before(h[c], e)) break;
        h[i] = h[c];
        i = c;
    }
    h[i] = e;
}

static entry_t *heap_pop(Releaser *r) {
    entry_t *top = r->heap[0];
    r->n--;
    if (r->n > 0) {
        r->heap[0] = r->heap[r->n];
        heap_down(r->heap, r->n, 0);
    }
    return top;
}

static int is_blocked(const int *fds, int n, int fd) {
    for (int i = 0; i < n; i++)
        if (fds[i] == fd) return 1;
    return 0;
}

/* Send entries[0..count) (all due): datagrams one sendmmsg per run of the same socket, stream
   entries one send() each, never to a descriptor in blocked or newly (those written short in this
   batch, appended here); stamps t_out/result. */
static void send_batch(Releaser *r, entry_t **entries, int count, const int *blocked, const int *nblocked,
                       int *newly, int *nnewly) {
    struct mmsghdr msgs[BATCH];
    struct iovec iov[BATCH];
    int i = 0;
    while (i < count) {
        if (entries[i]->stream) {
            entry_t *e = entries[i++];
            e->t_out = now_ns();
            if (is_blocked(blocked, *nblocked, e->fd) || is_blocked(newly, *nnewly, e->fd)) {
                e->result = SKIPPED;
                continue;
            }
            ssize_t n;
            do {
                n = send(e->fd, e->buf, (size_t)e->len, MSG_DONTWAIT | MSG_NOSIGNAL);
            } while (n < 0 && errno == EINTR);
            r->calls++;
            e->result = n < 0 ? -errno : (int)n;
            if (n < (ssize_t)e->len) {
                r->short_writes++;
                if (*nnewly < BATCH) newly[(*nnewly)++] = e->fd;
            }
            continue;
        }
        int j = i;
        while (j < count && entries[j]->fd == entries[i]->fd && !entries[j]->stream) j++;
        for (int k = i; k < j; k++) {
            entry_t *e = entries[k];
            iov[k].iov_base = (void *)e->buf;
            iov[k].iov_len = (size_t)e->len;
            memset(&msgs[k], 0, sizeof(msgs[k]));
            msgs[k].msg_hdr.msg_name = e->alen ? (void *)&e->addr : NULL;
            msgs[k].msg_hdr.msg_namelen = e->alen;
            msgs[k].msg_hdr.msg_iov = &iov[k];
            msgs[k].msg_hdr.msg_iovlen = 1;
        }
        int k = i;
        while (k < j) {
            int64_t t_out = now_ns();
            int rc = sendmmsg(entries[i]->fd, &msgs[k], (unsigned int)(j - k), MSG_DONTWAIT);
            r->calls++;
            if (rc < 0) {
                if (errno == EINTR) continue;
                entries[k]->t_out = t_out;
                entries[k]->result = -errno;
                k++;
                continue;
            }
            for (int m = k; m < k + rc; m++) {
                entries[m]->t_out = t_out;
                entries[m]->result = (int)msgs[m].msg_len;
            }
            k += rc;
        }
        i = j;
    }
}

static void *run(void *arg) {
    Releaser *r = (Releaser *)arg;
    apply_thread_policy(r->ncpus, r->cpus, r->fifo_priority, &r->affinity_errno, &r->fifo_errno);
    int64_t budget = (int64_t)(r->max_spin_share * (double)WINDOW_NS);
    int64_t window_end = now_ns() + WINDOW_NS, spun = 0;
    entry_t *batch[BATCH];
    pthread_mutex_lock(&r->mu);
    while (!r->stopping) {
        if (r->n == 0) {
            pthread_cond_wait(&r->cv, &r->mu);
            continue;
        }
        int64_t d = r->heap[0]->deadline;
        int64_t now = now_ns();
        if (now >= window_end) {
            window_end = now + WINDOW_NS;
            spun = 0;
        }
        int64_t lead = r->spin_ns;
        if (lead && spun >= budget) {
            lead = 0; /* the spin's budget is spent: sleep to the deadline itself */
        }
        if (d - now > lead) {
            if (lead == 0 && r->spin_ns) r->spin_capped++;
            struct timespec ts;
            int64_t wake = d - lead;
            ts.tv_sec = (time_t)(wake / 1000000000LL);
            ts.tv_nsec = (long)(wake % 1000000000LL);
            r->sleeps++;
            pthread_cond_timedwait(&r->cv, &r->mu, &ts);
            continue;
        }
        if (d > now) {
            pthread_mutex_unlock(&r->mu);
            int64_t t = now;
            while (t < d) t = now_ns();
            spun += t - now;
            r->spins++;
            pthread_mutex_lock(&r->mu);
            if (r->stopping) break;
        }
        now = now_ns();
        int count = 0;
        while (r->n > 0 && r->heap[0]->deadline <= now && count < BATCH) batch[count++] = heap_pop(r);
        if (count == 0) continue;
        r->sending = 1;
        int blocked[MAX_BLOCKED], nblocked = r->nblocked, newly[BATCH], nnewly = 0;
        memcpy(blocked, r->blocked, sizeof(int) * (size_t)nblocked);
        pthread_mutex_unlock(&r->mu);
        send_batch(r, batch, count, blocked, &nblocked, newly, &nnewly);
        if (r->record_delay_ns) {
            struct timespec hold = {(time_t)(r->record_delay_ns / 1000000000LL), (long)(r->record_delay_ns % 1000000000LL)};
            while (nanosleep(&hold, &hold) != 0 && errno == EINTR) {}
        }
        pthread_mutex_lock(&r->mu);
        for (int k = 0; k < nnewly; k++)
            if (!is_blocked(r->blocked, r->nblocked, newly[k]) && r->nblocked < MAX_BLOCKED)
                r->blocked[r->nblocked++] = newly[k];
        r->sending = 0;
        r->batches++;
        if (r->ndone + count > r->capdone) {
            Py_ssize_t cap = r->capdone ? r->capdone : 1024;
            while (cap < r->ndone + count) cap *= 2;
            entry_t **grown = realloc(r->done, (size_t)cap * sizeof(entry_t *));
            if (grown == NULL) { /* cannot keep them: they were sent, their records are lost */
                for (int k = 0; k < count; k++) batch[k]->result = -ENOMEM;
                count = (int)(r->capdone - r->ndone);
            } else {
                r->done = grown;
                r->capdone = cap;
            }
        }
        for (int k = 0; k < count; k++) {
            entry_t *e = batch[k];
            if (e->result == SKIPPED) r->skipped++;
            else if (e->result < 0) r->send_errors++;
            else r->sent++;
            if (e->result != SKIPPED && e->t_out - e->deadline > r->late_ns) r->late++;
            r->done[r->ndone++] = e;
        }
        pthread_cond_broadcast(&r->idle_cv);
    }
    pthread_mutex_unlock(&r->mu);
    return NULL;
}

static void free_entry(entry_t *e) {
    Py_XDECREF(e->payload);
    Py_XDECREF(e->owner);
    Py_XDECREF(e->item);
    PyMem_RawFree(e);
}

static int Releaser_init(Releaser *self, PyObject *args, PyObject *kwds) {
    static char *kwlist[] = {"spin_ns", "max_spin_share", "fifo_priority", "cpus", "late_ns", "record_delay_ns", NULL};
    long long spin_ns = 0, late_ns = -1, record_delay_ns = 0;
    double share = 1.0;
    int prio = 0;
    PyObject *cpus = NULL;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "|LdiOLL", kwlist, &spin_ns, &share, &prio, &cpus, &late_ns,
                                     &record_delay_ns))
        return -1;
    if (spin_ns < 0 || share <= 0 || share > 1 || prio < 0 || prio > 99 || record_delay_ns < 0) {
        PyErr_SetString(PyExc_ValueError,
                        "spin_ns >= 0, 0 < max_spin_share <= 1, fifo_priority 0-99, record_delay_ns >= 0");
        return -1;
    }
    self->record_delay_ns = record_delay_ns;
    self->spin_ns = spin_ns;
    self->late_ns = late_ns < 0 ? spin_ns : late_ns;
    self->max_spin_share = share;
    self->fifo_priority = prio;
    self->fifo_errno = prio > 0 ? -2 : -1; /* -2: asked, thread not started yet */
    self->ncpus = 0;
    self->affinity_errno = -1;
    if (parse_cpus(cpus, self->cpus, &self->ncpus, &self->affinity_errno) < 0) return -1;
    return 0;
}

static PyObject *Releaser_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    Releaser *self = (Releaser *)type->tp_alloc(type, 0);
    if (self == NULL) return NULL;
    pthread_mutex_init(&self->mu, NULL);
    pthread_cond_init(&self->cv, NULL);
    pthread_cond_init(&self->idle_cv, NULL);
    return (PyObject *)self;
}

static void stop_thread(Releaser *self) {
    if (!self->started) return;
    Py_BEGIN_ALLOW_THREADS
    pthread_mutex_lock(&self->mu);
    self->stopping = 1;
    pthread_cond_broadcast(&self->cv);
    pthread_mutex_unlock(&self->mu);
    pthread_join(self->thread, NULL);
    Py_END_ALLOW_THREADS
    self->started = 0;
}

static void Releaser_dealloc(Releaser *self) {
    stop_thread(self);
    for (Py_ssize_t i = 0; i < self->n; i++) free_entry(self->heap[i]);
    for (Py_ssize_t i = 0; i < self->ndone; i++) free_entry(self->done[i]);
    free(self->heap);
    free(self->done);
    pthread_mutex_destroy(&self->mu);
    pthread_cond_destroy(&self->cv);
    pthread_cond_destroy(&self->idle_cv);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *Releaser_start(Releaser *self, PyObject *Py_UNUSED(ignored)) {
    if (self->started) Py_RETURN_NONE;
    self->stopping = 0;
    int rc = pthread_create(&self->thread, NULL, run, self);
    if (rc != 0) {
        errno = rc;
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    self->started = 1;
    Py_RETURN_NONE;
}

static PyObject *Releaser_stop(Releaser *self, PyObject *Py_UNUSED(ignored)) {
    stop_thread(self);
    Py_RETURN_NONE;
}

/* push(deadline_ns, fd, address: bytes | None, payload: bytes, owner, item[, stream]) */
static PyObject *Releaser_push(Releaser *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 6 && nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "push(deadline_ns, fd, address, payload, owner, item[, stream])");
        return NULL;
    }
    int stream = nargs == 7 ? PyObject_IsTrue(args[6]) : 0;
    if (stream < 0) return NULL;
    if (stream && args[2] != Py_None) {
        PyErr_SetString(PyExc_ValueError, "push: a stream entry goes to its connected socket (address None)");
        return NULL;
    }
    long long deadline = PyLong_AsLongLong(args[0]);
    if (deadline == -1 && PyErr_Occurred()) return NULL;
    int fd = (int)PyLong_AsLong(args[1]);
    if (fd == -1 && PyErr_Occurred()) return NULL;
    if (fd < 0) {
        PyErr_SetString(PyExc_ValueError, "push: a closed socket (fd < 0)");
        return NULL;
    }
    PyObject *addr = args[2], *payload = args[3];
    if (!PyBytes_Check(payload)) {
        PyErr_SetString(PyExc_TypeError, "push: payload must be bytes");
        return NULL;
    }
    if (addr != Py_None && (!PyBytes_Check(addr) || PyBytes_GET_SIZE(addr) > (Py_ssize_t)sizeof(struct sockaddr_storage))) {
        PyErr_SetString(PyExc_TypeError, "push: address must be None or a packed sockaddr (pack_address)");
        return NULL;
    }
    entry_t *e = PyMem_RawCalloc(1, sizeof(entry_t));
    if (e == NULL) return PyErr_NoMemory();
    e->deadline = deadline;
    e->fd = fd;
    e->stream = stream;
    if (addr != Py_None) {
        e->alen = (socklen_t)PyBytes_GET_SIZE(addr);
        memcpy(&e->addr, PyBytes_AS_STRING(addr), e->alen);
    }
    e->buf = PyBytes_AS_STRING(payload);
    e->len = PyBytes_GET_SIZE(payload);
    Py_INCREF(payload);
    e->payload = payload;
    Py_INCREF(args[4]);
    e->owner = args[4];
    Py_INCREF(args[5]);
    e->item = args[5];
    pthread_mutex_lock(&self->mu);
    if (self->n == self->cap) {
        Py_ssize_t cap = self->cap ? self->cap * 2 : 1024;
        entry_t **grown = realloc(self->heap, (size_t)cap * sizeof(entry_t *));
        if (grown == NULL) {
            pthread_mutex_unlock(&self->mu);
            free_entry(e);
            return PyErr_NoMemory();
        }
        self->heap = grown;
        self->cap = cap;
    }
    e->seq = self->seq++;
    if (now_ns() - deadline > self->late_ns) self->pushed_late++;
    self->heap[self->n] = e;
    heap_up(self->heap, self->n);
    self->n++;
    if (self->heap[0] == e) pthread_cond_signal(&self->cv); /* a new earliest deadline */
    pthread_mutex_unlock(&self->mu);
    Py_RETURN_NONE;
}

/* drain(settle=False) -> list of (owner, item, t_out_ns, result): the datagrams sent since the last
   drain. With settle, a batch in flight is waited for first: its datagrams may already have reached
   their receiver while the thread has not recorded them yet, and a reader of counters who saw them
   arrive must find them counted. */
static PyObject *Releaser_drain(Releaser *self, PyObject *args, PyObject *kwds) {
    static char *kwlist[] = {"settle", NULL};
    int settle = 0;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "|p", kwlist, &settle)) return NULL;
    entry_t **done;
    Py_ssize_t n;
    if (settle) { /* the GIL is let go only here: the loop's own drains never hand it away */
        Py_BEGIN_ALLOW_THREADS
        pthread_mutex_lock(&self->mu);
        while (self->sending) pthread_cond_wait(&self->idle_cv, &self->mu);
        pthread_mutex_unlock(&self->mu);
        Py_END_ALLOW_THREADS
    }
    pthread_mutex_lock(&self->mu);
    done = self->done;
    n = self->ndone;
    self->done = NULL;
    self->ndone = 0;
    self->capdone = 0;
    pthread_mutex_unlock(&self->mu);
    PyObject *out = PyList_New(n);
    if (out == NULL) {
        for (Py_ssize_t i = 0; i < n; i++) free_entry(done[i]);
        free(done);
        return NULL;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        entry_t *e = done[i];
        PyObject *t = Py_BuildValue("(OOLi)", e->owner, e->item, (long long)e->t_out, e->result);
        free_entry(e);
        if (t == NULL) {
            for (Py_ssize_t k = i + 1; k < n; k++) free_entry(done[k]);
            free(done);
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, i, t);
    }
    free(done);
    return out;
}

/* cancel(owner) -> (dropped, [(item, t_out_ns, result)]): drop every queued entry of owner (its
   sockets are about to close, or its stream takes them back), wait for a batch in flight to finish,
   so no send can reach a descriptor number after it is reused, and hand back, in send order, the
   owner's entries already sent but not drained. */
static PyObject *Releaser_cancel(Releaser *self, PyObject *owner) {
    Py_ssize_t dropped = 0, keep = 0, taken = 0;
    entry_t **gone = NULL, **mine = NULL;
    pthread_mutex_lock(&self->mu);
    if (self->n) gone = malloc((size_t)self->n * sizeof(entry_t *));
    for (Py_ssize_t i = 0; i < self->n; i++) {
        entry_t *e = self->heap[i];
        if (e->owner == owner && gone != NULL) gone[dropped++] = e;
        else self->heap[keep++] = e;
    }
    self->n = keep;
    for (Py_ssize_t i = keep / 2; i-- > 0;) heap_down(self->heap, self->n, i);
    pthread_cond_signal(&self->cv);
    while (self->sending) pthread_cond_wait(&self->idle_cv, &self->mu);
    if (self->ndone) mine = malloc((size_t)self->ndone * sizeof(entry_t *));
    if (mine != NULL) {
        keep = 0;
        for (Py_ssize_t i = 0; i < self->ndone; i++) {
            entry_t *e = self->done[i];
            if (e->owner == owner) mine[taken++] = e;
            else self->done[keep++] = e;
        }
        self->ndone = keep;
    }
    pthread_mutex_unlock(&self->mu);
    for (Py_ssize_t i = 0; i < dropped; i++) free_entry(gone[i]);
    free(gone);
    PyObject *list = PyList_New(taken);
    for (Py_ssize_t i = 0; i < taken; i++) {
        entry_t *e = mine[i];
        if (list != NULL) {
            PyObject *t = Py_BuildValue("(OLi)", e->item, (long long)e->t_out, e->result);
            if (t == NULL) Py_CLEAR(list);
            else PyList_SET_ITEM(list, i, t);
        }
        free_entry(e);
    }
    free(mine);
    if (list == NULL) return NULL;
    return Py_BuildValue("(nN)", dropped, list);
}

/* unblock(fd): stream writes to fd may go again (after the relay took back its skipped entries). */
static PyObject *Releaser_unblock(Releaser *self, PyObject *arg) {
    int fd = (int)PyLong_AsLong(arg);
    if (fd == -1 && PyErr_Occurred()) return NULL;
    int found = 0;
    pthread_mutex_lock(&self->mu);
    for (int i = 0; i < self->nblocked; i++) {
        if (self->blocked[i] == fd) {
            self->blocked[i] = self->blocked[--self->nblocked];
            found = 1;
            break;
        }
    }
    pthread_mutex_unlock(&self->mu);
    return PyBool_FromLong(found);
}

static PyObject *Releaser_queued(Releaser *self, PyObject *Py_UNUSED(ignored)) {
    pthread_mutex_lock(&self->mu);
    Py_ssize_t n = self->n + self->ndone + (self->sending ? 1 : 0);
    pthread_mutex_unlock(&self->mu);
    return PyLong_FromSsize_t(n);
}

static PyObject *outcome(int err) {
    if (err == -1) return PyUnicode_FromString("off");
    if (err == -2) return PyUnicode_FromString("pending");
    if (err == 0) return PyUnicode_FromString("on");
    const char *name = err == EPERM ? "EPERM" : err == EINVAL ? "EINVAL" : NULL;
    if (name) return PyUnicode_FromFormat("refused: %s", name);
    return PyUnicode_FromFormat("refused: errno %d", err);
}

static PyObject *Releaser_stats(Releaser *self, PyObject *Py_UNUSED(ignored)) {
    pthread_mutex_lock(&self->mu);
    unsigned long long sent = self->sent, errs = self->send_errors, skipped = self->skipped, late = self->late,
                       short_writes = self->short_writes, pushed_late = self->pushed_late,
                       sleeps = self->sleeps,
                       spins = self->spins, capped = self->spin_capped, batches = self->batches, calls = self->calls;
    int fifo = self->fifo_errno, aff = self->affinity_errno;
    pthread_mutex_unlock(&self->mu);
    PyObject *f = outcome(fifo), *a = outcome(aff);
    PyObject *d = Py_BuildValue("{sKsKsKsKsKsKsKsKsKsKsKsNsN}", "sent", sent, "send_errors", errs, "skipped", skipped,
                                "pushed_late", pushed_late,
                                "short_writes", short_writes,
                                "late", late,
                                "sleeps", sleeps, "spins", spins, "spin_capped", capped, "batches", batches,
                                "sendmmsg_calls", calls, "sched_fifo", f, "cpu_affinity", a);
    return d;
}

static PyMethodDef Releaser_methods[] = {
    {"start", (PyCFunction)Releaser_start, METH_NOARGS, "Start the release thread."},
    {"stop", (PyCFunction)Releaser_stop, METH_NOARGS, "Stop and join the release thread; queued datagrams stay queued."},
    {"push", (PyCFunction)(void (*)(void))Releaser_push, METH_FASTCALL,
     "push(deadline_ns, fd, address, payload, owner, item): send payload on fd at deadline_ns."},
    {"drain", (PyCFunction)(void (*)(void))Releaser_drain, METH_VARARGS | METH_KEYWORDS,
     "drain(settle=False): the sent datagrams, [(owner, item, t_out_ns, result)]; settle waits for a batch in flight."},
    {"cancel", (PyCFunction)Releaser_cancel, METH_O, "cancel(owner) -> (dropped, [(item, t_out, result)]): drop owner's queued entries, return its sent ones."},
    {"unblock", (PyCFunction)Releaser_unblock, METH_O, "unblock(fd): stream writes to fd may go again."},
    {"queued", (PyCFunction)Releaser_queued, METH_NOARGS, "Datagrams queued or sent but not drained yet."},
    {"stats", (PyCFunction)Releaser_stats, METH_NOARGS, "Counters and the thread's scheduling outcomes."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject ReleaserType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "testbed.net.fast._release.Releaser",
    .tp_basicsize = sizeof(Releaser),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "A native thread sending datagrams at absolute CLOCK_REALTIME deadlines, without the GIL.",
    .tp_new = Releaser_new,
    .tp_init = (initproc)Releaser_init,
    .tp_dealloc = (destructor)Releaser_dealloc,
    .tp_methods = Releaser_methods,
};


/* ================================================================ the compiled TCP reader
 *
 * A native thread that reads the TCP relay's sockets as soon as the kernel has bytes for them and
 * stamps each read, so the ingress time the link model admits a chunk at no longer depends on when
 * the Python reactor gets the GIL and a core. A TCP read carries one stamp (the kernel merges queued
 * segments, and their stamps, while nobody reads), so a reader that wakes late admits the bytes that
 * waited with the newest one's arrival: only a prompt reader keeps the stamps honest. The thread
 * epolls the registered descriptors, reads each ready one once (recvmsg, SO_TIMESTAMPNS where the
 * socket has it, else clock_gettime right after the read), and queues (token, stamp, bytes); it
 * signals an eventfd when the queue was empty, which the reactor selects on and drains. The model,
 * in Python, still decides every fate and egress time. A descriptor leaves the epoll set at EOF or a
 * read error (reported once), or when Python removes it (pause, close): once remove() returns the
 * thread reads it no more, so a descriptor number reused later is never read for a closed owner.
 */
#include <sys/epoll.h>
#include <sys/eventfd.h>
#include <unistd.h>

#define MAX_WATCHED 1024

typedef struct {
    uint64_t token;
    int64_t stamp;
    Py_ssize_t n; /* > 0 bytes; 0 EOF; < 0 -errno */
    char *buf;
} read_t;

typedef struct {
    PyObject_HEAD
    pthread_mutex_t mu;
    pthread_t thread;
    int started, stopping;
    int epfd, notify_fd, wake_fd;
    int fds[MAX_WATCHED];
    uint64_t tokens[MAX_WATCHED];
    int nwatched;
    read_t *items;
    Py_ssize_t nitems, capitems;
    size_t chunk;
    char *rbuf;
    int fifo_priority, ncpus, cpus[64];
    int fifo_errno, affinity_errno;
    unsigned long long reads, bytes, eofs, errors, wakeups, kernel_stamps;
} Reader;

static int watched_index(Reader *r, int fd) {
    for (int i = 0; i < r->nwatched; i++)
        if (r->fds[i] == fd) return i;
    return -1;
}

static void unwatch_locked(Reader *r, int i) {
    epoll_ctl(r->epfd, EPOLL_CTL_DEL, r->fds[i], NULL);
    r->nwatched--;
    r->fds[i] = r->fds[r->nwatched];
    r->tokens[i] = r->tokens[r->nwatched];
}

static void *reader_run(void *arg) {
    Reader *r = (Reader *)arg;
    apply_thread_policy(r->ncpus, r->cpus, r->fifo_priority, &r->affinity_errno, &r->fifo_errno);
    struct epoll_event evs[64];
    char control[CMSG_SPACE(sizeof(struct timespec)) + 64];
    for (;;) {
        int n = epoll_wait(r->epfd, evs, 64, -1);
        if (n < 0) {
            if (errno == EINTR) continue;
            break;
        }
        pthread_mutex_lock(&r->mu);
        if (r->stopping) {
            pthread_mutex_unlock(&r->mu);
            break;
        }
        r->wakeups++;
        int notify = 0;
        for (int k = 0; k < n; k++) {
            int fd = evs[k].data.fd;
            if (fd == r->wake_fd) continue;
            int i = watched_index(r, fd);
            if (i < 0) continue; /* removed since epoll_wait returned */
            if (r->nitems == r->capitems) { /* room first: bytes once read must not be lost */
                Py_ssize_t cap = r->capitems ? r->capitems * 2 : 256;
                read_t *grown = realloc(r->items, (size_t)cap * sizeof(read_t));
                if (grown == NULL) continue; /* they stay in the kernel: read again at the next wake */
                r->items = grown;
                r->capitems = cap;
            }
            struct iovec iov = {r->rbuf, r->chunk};
            struct msghdr msg;
            memset(&msg, 0, sizeof(msg));
            msg.msg_iov = &iov;
            msg.msg_iovlen = 1;
            msg.msg_control = control;
            msg.msg_controllen = sizeof(control);
            ssize_t got;
            do {
                got = recvmsg(fd, &msg, MSG_DONTWAIT);
            } while (got < 0 && errno == EINTR);
            int64_t now = now_ns();
            if (got < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) continue;
            int64_t stamp = now;
            if (got > 0) {
                for (struct cmsghdr *c = CMSG_FIRSTHDR(&msg); c != NULL; c = CMSG_NXTHDR(&msg, c)) {
                    if (c->cmsg_level == SOL_SOCKET && c->cmsg_type == SCM_TIMESTAMPNS &&
                        c->cmsg_len >= CMSG_LEN(sizeof(struct timespec))) {
                        struct timespec ts;
                        memcpy(&ts, CMSG_DATA(c), sizeof(ts));
                        int64_t k_ns = (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
                        if (k_ns > 0 && k_ns <= now) {
                            stamp = k_ns;
                            r->kernel_stamps++;
                        }
                    }
                }
            }
            read_t *it = &r->items[r->nitems];
            it->token = r->tokens[i];
            it->stamp = stamp;
            it->buf = NULL;
            if (got > 0) {
                it->buf = malloc((size_t)got);
                if (it->buf == NULL) {
                    got = -ENOMEM;
                } else {
                    memcpy(it->buf, r->rbuf, (size_t)got);
                }
                r->reads++;
                r->bytes += got > 0 ? (unsigned long long)got : 0;
                it->n = got;
            } else {
                it->n = got == 0 ? 0 : -errno;
            }
            if (it->n <= 0) { /* EOF or an error: reported once, the descriptor leaves the set */
                if (it->n == 0) r->eofs++;
                else r->errors++;
                unwatch_locked(r, i);
            }
            if (r->nitems == 0) notify = 1;
            r->nitems++;
        }
        pthread_mutex_unlock(&r->mu);
        if (notify) {
            uint64_t one = 1;
            ssize_t w = write(r->notify_fd, &one, sizeof(one));
            (void)w;
        }
    }
    return NULL;
}

static int Reader_init(Reader *self, PyObject *args, PyObject *kwds) {
    static char *kwlist[] = {"fifo_priority", "cpus", "chunk", NULL};
    int prio = 0;
    Py_ssize_t chunk = 256 * 1024;
    PyObject *cpus = NULL;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "|iOn", kwlist, &prio, &cpus, &chunk)) return -1;
    if (prio < 0 || prio > 99 || chunk < 1 || chunk > (1 << 26)) {
        PyErr_SetString(PyExc_ValueError, "fifo_priority 0-99, 1 <= chunk <= 64 MiB");
        return -1;
    }
    if (self->started) {
        PyErr_SetString(PyExc_RuntimeError, "Reader already started");
        return -1;
    }
    self->fifo_priority = prio;
    self->fifo_errno = prio > 0 ? -2 : -1;
    self->affinity_errno = -1;
    self->ncpus = 0;
    if (parse_cpus(cpus, self->cpus, &self->ncpus, &self->affinity_errno) < 0) return -1;
    free(self->rbuf);
    self->chunk = (size_t)chunk;
    self->rbuf = malloc(self->chunk);
    if (self->rbuf == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    return 0;
}

static PyObject *Reader_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    Reader *self = (Reader *)type->tp_alloc(type, 0);
    if (self == NULL) return NULL;
    pthread_mutex_init(&self->mu, NULL);
    self->epfd = epoll_create1(EPOLL_CLOEXEC);
    self->notify_fd = eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC);
    self->wake_fd = eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC);
    if (self->epfd < 0 || self->notify_fd < 0 || self->wake_fd < 0) {
        PyErr_SetFromErrno(PyExc_OSError);
        if (self->epfd >= 0) close(self->epfd);
        if (self->notify_fd >= 0) close(self->notify_fd);
        if (self->wake_fd >= 0) close(self->wake_fd);
        pthread_mutex_destroy(&self->mu);
        Py_TYPE(self)->tp_free((PyObject *)self);
        return NULL;
    }
    struct epoll_event ev;
    memset(&ev, 0, sizeof(ev));
    ev.events = EPOLLIN;
    ev.data.fd = self->wake_fd;
    epoll_ctl(self->epfd, EPOLL_CTL_ADD, self->wake_fd, &ev);
    return (PyObject *)self;
}

static void reader_stop_thread(Reader *self) {
    if (!self->started) return;
    Py_BEGIN_ALLOW_THREADS
    pthread_mutex_lock(&self->mu);
    self->stopping = 1;
    pthread_mutex_unlock(&self->mu);
    uint64_t one = 1;
    ssize_t w = write(self->wake_fd, &one, sizeof(one));
    (void)w;
    pthread_join(self->thread, NULL);
    Py_END_ALLOW_THREADS
    self->started = 0;
}

static void Reader_dealloc(Reader *self) {
    reader_stop_thread(self);
    for (Py_ssize_t i = 0; i < self->nitems; i++) free(self->items[i].buf);
    free(self->items);
    free(self->rbuf);
    close(self->epfd);
    close(self->notify_fd);
    close(self->wake_fd);
    pthread_mutex_destroy(&self->mu);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *Reader_start(Reader *self, PyObject *Py_UNUSED(ignored)) {
    if (self->started) Py_RETURN_NONE;
    if (self->rbuf == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "Reader not initialised");
        return NULL;
    }
    self->stopping = 0;
    int rc = pthread_create(&self->thread, NULL, reader_run, self);
    if (rc != 0) {
        errno = rc;
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    self->started = 1;
    Py_RETURN_NONE;
}

static PyObject *Reader_stop(Reader *self, PyObject *Py_UNUSED(ignored)) {
    reader_stop_thread(self);
    Py_RETURN_NONE;
}

/* add(fd, token): read fd from now on; its reads come back with token. */
static PyObject *Reader_add(Reader *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "add(fd, token)");
        return NULL;
    }
    int fd = (int)PyLong_AsLong(args[0]);
    if (fd == -1 && PyErr_Occurred()) return NULL;
    unsigned long long token = PyLong_AsUnsignedLongLong(args[1]);
    if (token == (unsigned long long)-1 && PyErr_Occurred()) return NULL;
    if (fd < 0) {
        PyErr_SetString(PyExc_ValueError, "add: a closed socket (fd < 0)");
        return NULL;
    }
    pthread_mutex_lock(&self->mu);
    struct epoll_event ev;
    memset(&ev, 0, sizeof(ev));
    ev.events = EPOLLIN | EPOLLRDHUP;
    ev.data.fd = fd;
    int i = watched_index(self, fd);
    if (i >= 0) {
        /* still listed: the same socket (a new token), or a new one on a number closed without
           remove() (the kernel dropped that one from the set): watch it either way */
        self->tokens[i] = token;
        if (epoll_ctl(self->epfd, EPOLL_CTL_MOD, fd, &ev) < 0 && errno == ENOENT)
            epoll_ctl(self->epfd, EPOLL_CTL_ADD, fd, &ev);
        pthread_mutex_unlock(&self->mu);
        Py_RETURN_NONE;
    }
    if (self->nwatched >= MAX_WATCHED) {
        pthread_mutex_unlock(&self->mu);
        PyErr_SetString(PyExc_OSError, "add: too many descriptors watched");
        return NULL;
    }
    if (epoll_ctl(self->epfd, EPOLL_CTL_ADD, fd, &ev) < 0) {
        int err = errno;
        pthread_mutex_unlock(&self->mu);
        errno = err;
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    self->fds[self->nwatched] = fd;
    self->tokens[self->nwatched] = token;
    self->nwatched++;
    pthread_mutex_unlock(&self->mu);
    Py_RETURN_NONE;
}

/* remove(fd) -> bool: fd is read no more once this returns (False: it was not watched). */
static PyObject *Reader_remove(Reader *self, PyObject *arg) {
    int fd = (int)PyLong_AsLong(arg);
    if (fd == -1 && PyErr_Occurred()) return NULL;
    pthread_mutex_lock(&self->mu);
    int i = watched_index(self, fd);
    if (i >= 0) unwatch_locked(self, i);
    pthread_mutex_unlock(&self->mu);
    return PyBool_FromLong(i >= 0);
}

/* drain() -> [(token, stamp_ns, data: bytes (b"" at EOF), err: 0 or -errno)] in read order. */
static PyObject *Reader_drain(Reader *self, PyObject *Py_UNUSED(ignored)) {
    uint64_t count;
    ssize_t rd = read(self->notify_fd, &count, sizeof(count));
    (void)rd;
    read_t *items;
    Py_ssize_t n;
    pthread_mutex_lock(&self->mu);
    items = self->items;
    n = self->nitems;
    self->items = NULL;
    self->nitems = 0;
    self->capitems = 0;
    pthread_mutex_unlock(&self->mu);
    PyObject *out = PyList_New(n);
    for (Py_ssize_t i = 0; i < n; i++) {
        read_t *it = &items[i];
        if (out != NULL) {
            PyObject *t = Py_BuildValue("(KLy#i)", (unsigned long long)it->token, (long long)it->stamp,
                                        it->buf ? it->buf : "", it->n > 0 ? it->n : (Py_ssize_t)0,
                                        it->n < 0 ? (int)it->n : 0);
            if (t == NULL) Py_CLEAR(out);
            else PyList_SET_ITEM(out, i, t);
        }
        free(it->buf);
    }
    free(items);
    return out;
}

static PyObject *Reader_fileno(Reader *self, PyObject *Py_UNUSED(ignored)) {
    return PyLong_FromLong(self->notify_fd);
}

static PyObject *Reader_stats(Reader *self, PyObject *Py_UNUSED(ignored)) {
    pthread_mutex_lock(&self->mu);
    unsigned long long reads = self->reads, bytes = self->bytes, eofs = self->eofs, errs = self->errors,
                       wakeups = self->wakeups, kstamps = self->kernel_stamps;
    int fifo = self->fifo_errno, aff = self->affinity_errno, watched = self->nwatched;
    Py_ssize_t queued = self->nitems;
    pthread_mutex_unlock(&self->mu);
    return Py_BuildValue("{sKsKsKsKsKsKsisnsNsN}", "reads", reads, "bytes", bytes, "eofs", eofs, "read_errors", errs,
                         "wakeups", wakeups, "kernel_stamps", kstamps, "watched", watched, "queued", queued,
                         "sched_fifo", outcome(fifo), "cpu_affinity", outcome(aff));
}

static PyMethodDef Reader_methods[] = {
    {"start", (PyCFunction)Reader_start, METH_NOARGS, "Start the reader thread."},
    {"stop", (PyCFunction)Reader_stop, METH_NOARGS, "Stop and join the reader thread."},
    {"add", (PyCFunction)(void (*)(void))Reader_add, METH_FASTCALL, "add(fd, token): read fd; reads carry token."},
    {"remove", (PyCFunction)Reader_remove, METH_O, "remove(fd) -> bool: fd is read no more once this returns."},
    {"drain", (PyCFunction)Reader_drain, METH_NOARGS, "The reads since the last drain: [(token, stamp_ns, data, err)]."},
    {"fileno", (PyCFunction)Reader_fileno, METH_NOARGS, "An eventfd readable while reads wait to be drained."},
    {"stats", (PyCFunction)Reader_stats, METH_NOARGS, "Counters and the thread's scheduling outcomes."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject ReaderType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "testbed.net.fast._release.Reader",
    .tp_basicsize = sizeof(Reader),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "A native thread reading stream sockets as data arrives and stamping each read, without the GIL.",
    .tp_new = Reader_new,
    .tp_init = (initproc)Reader_init,
    .tp_dealloc = (destructor)Reader_dealloc,
    .tp_methods = Reader_methods,
};

/* pack_address(host, port) -> bytes: the sockaddr_in / sockaddr_in6 of a numeric address. */
static PyObject *pack_address(PyObject *mod, PyObject *args) {
    const char *host;
    int port;
    if (!PyArg_ParseTuple(args, "si", &host, &port)) return NULL;
    if (port < 0 || port > 65535) {
        PyErr_SetString(PyExc_ValueError, "port 0-65535");
        return NULL;
    }
    struct sockaddr_in a4;
    struct sockaddr_in6 a6;
    memset(&a4, 0, sizeof(a4));
    memset(&a6, 0, sizeof(a6));
    if (inet_pton(AF_INET, host, &a4.sin_addr) == 1) {
        a4.sin_family = AF_INET;
        a4.sin_port = htons((uint16_t)port);
        return PyBytes_FromStringAndSize((const char *)&a4, sizeof(a4));
    }
    if (inet_pton(AF_INET6, host, &a6.sin6_addr) == 1) {
        a6.sin6_family = AF_INET6;
        a6.sin6_port = htons((uint16_t)port);
        return PyBytes_FromStringAndSize((const char *)&a6, sizeof(a6));
    }
    PyErr_Format(PyExc_ValueError, "%s: not a numeric IPv4 or IPv6 address", host);
    return NULL;
}

static PyMethodDef module_methods[] = {
    {"pack_address", pack_address, METH_VARARGS, "pack_address(host, port) -> packed sockaddr bytes"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_release", "The relays' compiled release thread and TCP reader.", -1, module_methods,
};

PyMODINIT_FUNC PyInit__release(void) {
    if (PyType_Ready(&ReleaserType) < 0 || PyType_Ready(&ReaderType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    if (PyModule_AddIntConstant(m, "SKIPPED", SKIPPED) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    Py_INCREF(&ReleaserType);
    if (PyModule_AddObject(m, "Releaser", (PyObject *)&ReleaserType) < 0) {
        Py_DECREF(&ReleaserType);
        Py_DECREF(m);
        return NULL;
    }
    Py_INCREF(&ReaderType);
    if (PyModule_AddObject(m, "Reader", (PyObject *)&ReaderType) < 0) {
        Py_DECREF(&ReaderType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
