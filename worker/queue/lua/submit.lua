-- KEYS: job, idem ('' when none). ARGV: P, id, fingerprint, idem_ttl_ms, stream, then field/value pairs.
if KEYS[2] ~= '' then
  local existing = redis.call('GET', KEYS[2])
  if existing then
    local fingerprint = redis.call('HGET', P .. 'job:' .. existing, 'fingerprint')
    if fingerprint then
      if fingerprint ~= ARGV[3] then return {'conflict', existing} end
      return {'existing', existing}
    end
  end
end
local id, stream = ARGV[2], ARGV[5]
local seq = redis.call('INCR', P .. 'seq')
redis.call('HSET', KEYS[1], unpack(ARGV, 6))
local preset = redis.call('HGET', KEYS[1], 'preset')
if redis.call('SADD', P .. 'streams:' .. preset, stream) == 1 or redis.call('EXISTS', stream) == 0 then
  pcall(redis.call, 'XGROUP', 'CREATE', stream, 'workers', '0', 'MKSTREAM')
end
local entry = redis.call('XADD', stream, '*', 'job', id)
redis.call('HSET', KEYS[1], 'seq', seq, 'entry_id', entry, 'stream', stream)
redis.call('ZADD', P .. 'queued:' .. preset, seq, id)
redis.call('ZADD', P .. 'jobs', seq, id)
if KEYS[2] ~= '' then redis.call('SET', KEYS[2], id, 'PX', ARGV[4]) end
return {'created', id}
