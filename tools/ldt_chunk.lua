-- Wireshark dissector for the agent download's chunk replies ("LDCK", version 1).
--
--   tshark -X lua_script:tools/ldt_chunk.lua -r link.pcap -Y ldck -T fields -e ldck.index -e ldck.count -e ldck.length
--   tshark -X lua_script:tools/ldt_cp.lua -X lua_script:tools/ldt_chunk.lua -r link.pcap   (CP and chunks)
--   wireshark -X lua_script:tools/ldt_chunk.lua link.pcap
--
-- The format is testbed/bundles/store.py's (frame_chunk; its module doc has the table): the RSU's
-- agent store answers "<bundle>/chunk/<k>" with a 32-byte little-endian header, then the chunk's
-- bytes. The downloader (testbed/nodes/download.py) checks every field against the chunk it asked
-- for and strips the header; the chunk's sha256 (transfer index, TUF metadata) is over the bytes
-- after it.
--
--   offset  bytes  field             tshark field
--   0       4      magic "LDCK"      ldck.magic
--   4       1      version (1)       ldck.version
--   5       1      flags (0)         ldck.flags
--   6       2      header bytes (32) ldck.header_bytes
--   8       4      chunk index k     ldck.index
--   12      4      chunk count       ldck.count
--   16      4      payload bytes     ldck.length
--   20      4      chunk size        ldck.chunk_size   (ldck.offset = k * chunk size, generated)
--   24      8      sha256(name)[:8]  ldck.name_hash
--   32      ...    the chunk         ldck.head (its first 16 bytes at most), ldck.captured (bytes in this packet)
--
-- A chunk reply travels inside zenoh's framing (a 2-byte batch length on TCP, then zenoh's transport
-- and network messages), so this is a post-dissector, as ldt_cp.lua: it looks for the magic "LDCK"
-- anywhere in each packet and dissects each header it finds whose fields are plausible (version 1,
-- 32 header bytes, flags 0, index < count, payload <= chunk size, chunk size 1 KiB..64 MiB; four
-- random bytes that happen to read "LDCK" inside a chunk fail these). A chunk is larger than a TCP
-- segment and than a zenoh batch (64 KiB): the packet that carries its header shows the header and
-- the first payload bytes, the rest of the chunk is in later packets and is not reassembled. A
-- header that a TCP segment boundary cuts in two is shown on the packet that completes it (the
-- dissector keeps the last 31 payload bytes of each stream's direction): there, its fields come from
-- a second data tab, "LDCK header across two segments".
--
-- What it can see in a run: only an open bus (security.bus: open) carries the chunks in the clear
-- (plain zenoh over tcp/). By default every TCP endpoint of the bus is tls/ (docs/security.md): the
-- download's chunks are ciphertext on the wire and nothing is dissected. The transfer index and the
-- TUF metadata replies are JSON and carry no header (tshark's "Follow TCP stream" shows them).
-- tshark resolves the lua_script path against its working directory: from outside the repository,
-- name the file with its full path, else tshark answers "ldck is neither a field nor a protocol name".
-- tests/test_dissector.py checks it on a pcap the project's PcapWriter wrote and on a real zenoh
-- transfer through the TCP relay.

local ldck = Proto("ldck", "LDT agent download chunk")
local f = ldck.fields

f.magic = ProtoField.string("ldck.magic", "Magic")
f.version = ProtoField.uint8("ldck.version", "Version")
f.flags = ProtoField.uint8("ldck.flags", "Flags", base.HEX)
f.header_bytes = ProtoField.uint16("ldck.header_bytes", "Header bytes")
f.index = ProtoField.uint32("ldck.index", "Chunk index")
f.count = ProtoField.uint32("ldck.count", "Chunk count")
f.length = ProtoField.uint32("ldck.length", "Payload bytes (the chunk)")
f.chunk_size = ProtoField.uint32("ldck.chunk_size", "Chunk size of the bundle")
f.offset = ProtoField.uint64("ldck.offset", "Offset in the transfer image")
f.name_hash = ProtoField.bytes("ldck.name_hash", "Bundle name hash (sha256(name)[:8])")
f.head = ProtoField.bytes("ldck.head", "First bytes of the chunk")
f.captured = ProtoField.uint32("ldck.captured", "Chunk bytes in this packet")

local HEADER_BYTES, VERSION = 32, 1
local MIN_CHUNK, MAX_CHUNK = 1024, 64 * 1024 * 1024
local HEAD_BYTES = 16

-- a header at off whose fields are plausible (see the comment at the top)
local function plausible(tvb, off)
  if tvb:len() - off < HEADER_BYTES then return false end
  local k, count = tvb(off + 8, 4):le_uint(), tvb(off + 12, 4):le_uint()
  local length, size = tvb(off + 16, 4):le_uint(), tvb(off + 20, 4):le_uint()
  return tvb(off + 4, 1):uint() == VERSION and tvb(off + 5, 1):uint() == 0
     and tvb(off + 6, 2):le_uint() == HEADER_BYTES and k < count
     and size >= MIN_CHUNK and size <= MAX_CHUNK and length <= size
end

local function dissect_one(tvb, off, tree)
  local len = tvb:len()
  local k, size = tvb(off + 8, 4):le_uint(), tvb(off + 20, 4):le_uint()
  local length = tvb(off + 16, 4):le_uint()
  local avail = math.min(length, len - off - HEADER_BYTES)
  local t = tree:add(ldck, tvb(off, HEADER_BYTES + avail))
  t:add(f.magic, tvb(off, 4))
  t:add(f.version, tvb(off + 4, 1))
  t:add(f.flags, tvb(off + 5, 1))
  t:add_le(f.header_bytes, tvb(off + 6, 2))
  t:add_le(f.index, tvb(off + 8, 4))
  t:add_le(f.count, tvb(off + 12, 4))
  t:add_le(f.length, tvb(off + 16, 4))
  t:add_le(f.chunk_size, tvb(off + 20, 4))
  t:add(f.offset, UInt64(k) * size):set_generated()
  t:add(f.name_hash, tvb(off + 24, 8))
  t:add(f.captured, avail):set_generated()
  if avail > 0 then
    t:add(f.head, tvb(off + HEADER_BYTES, math.min(HEAD_BYTES, avail)))
  end
  if avail < length then
    t:add_expert_info(PI_REASSEMBLE, PI_NOTE,
                      string.format("%d of %d chunk bytes here; the rest is in later packets (not reassembled)",
                                    avail, length))
  end
  return HEADER_BYTES + avail
end

local tcp_stream, tcp_len, tcp_srcport = Field.new("tcp.stream"), Field.new("tcp.len"), Field.new("tcp.srcport")
-- per TCP stream and direction: the last HEADER_BYTES - 1 payload bytes of its latest packet (first pass),
-- and per packet the tail of the one before it (every pass: Wireshark dissects packets again in any order)
local tail_of, carry_of = {}, {}

-- every plausible header starting at a 0-based offset first .. last of tvb; returns "k/count" strings
local function scan(tvb, tree, first, last, found)
  local len = tvb:len()
  local bytes = tvb:raw(0, len)
  local start = first + 1
  while start <= last + 1 do
    local i = string.find(bytes, "LDCK", start, true)
    if not i or i > last + 1 then break end
    local off = i - 1
    if plausible(tvb, off) then
      local used = dissect_one(tvb, off, tree)
      found[#found + 1] = string.format("%d/%d", tvb(off + 8, 4):le_uint(), tvb(off + 12, 4):le_uint())
      start = i + used
    else
      start = i + 4
    end
  end
end

function ldck.dissector(tvb, pinfo, tree)
  local len = tvb:len()
  local found = {}
  -- a header that the previous segment of this stream began: its tail, then this packet's first bytes
  local stream, plen, sport = tcp_stream(), tcp_len(), tcp_srcport()
  if stream and plen and sport then
    local key = tostring(stream.value) .. ":" .. tostring(sport.value)
    local n = math.min(plen.value, len)
    if not pinfo.visited then
      carry_of[pinfo.number] = tail_of[key]
      if n > 0 then tail_of[key] = tvb(len - math.min(n, HEADER_BYTES - 1), math.min(n, HEADER_BYTES - 1)):bytes() end
    end
    local carry = carry_of[pinfo.number]
    -- a magic that starts in the carried tail: then the tail and all of this packet's payload, as one tvb
    if carry and n > 0 and string.find((carry .. tvb(len - n, math.min(n, 3)):bytes()):raw(), "LDCK", 1, true) then
      scan((carry .. tvb(len - n, n):bytes()):tvb("LDCK header across two segments"), tree, 0, carry:len() - 1,
           found)
    end
  end
  if len >= HEADER_BYTES then scan(tvb, tree, 0, len - 1, found) end
  if #found > 0 then
    pinfo.cols.protocol:set("LDCK")
    pinfo.cols.info:append(" [chunk " .. table.concat(found, ", ") .. "]")
  end
end

register_postdissector(ldck)
