-- KEYS: the six job keys, then seq, streams:<preset>, presets, owner:<owner>:jobs, owners, and
-- owner:<owner>:idem:<key> when the request has an Idempotency-Key.
-- ARGV: id, owner, preset, fingerprint, idem_ttl_ms, max_owner_queued ('' for none), stale_id (an id
-- whose record is gone, so its key may be reused; '' for none), then the record's field/value pairs.
-- The idempotency key's value is '<id>|<fingerprint>'. Returns {'created'|'existing'|'conflict', id}
-- or {'full', queued}.
local idem = KEYS[12]
local id, owner, preset, fingerprint = ARGV[1], ARGV[2], ARGV[3], ARGV[4]
if idem then
  local existing = redis.call('GET', idem)
  if existing then
    local bar = string.find(existing, '|', 1, true)
    local existing_id, existing_fingerprint = existing, ''
    if bar then
      existing_id, existing_fingerprint = string.sub(existing, 1, bar - 1), string.sub(existing, bar + 1)
    end
    if existing_id ~= ARGV[7] then
      if existing_fingerprint ~= fingerprint then return {'conflict', existing_id} end
      return {'existing', existing_id}
    end
  end
end
if ARGV[6] ~= '' then
  local queued = redis.call('ZCARD', SETS.owner_queued)
  if queued >= tonumber(ARGV[6]) then return {'full', tostring(queued)} end
end
local seq = redis.call('INCR', KEYS[7])
redis.call('HSET', JOB, unpack(ARGV, 8))
if redis.call('SADD', KEYS[8], STREAM) == 1 or redis.call('EXISTS', STREAM) == 0 then
  pcall(redis.call, 'XGROUP', 'CREATE', STREAM, 'workers', '0', 'MKSTREAM')
end
redis.call('SADD', KEYS[9], preset)
redis.call('SADD', KEYS[11], owner)
local entry = redis.call('XADD', STREAM, '*', 'job', id, 'owner', owner)
redis.call('HSET', JOB, 'seq', seq, 'entry_id', entry, 'stream', STREAM)
redis.call('ZADD', SETS.queued, seq, id)
redis.call('ZADD', SETS.owner_queued, seq, id)
redis.call('ZADD', KEYS[10], seq, id)
if idem then redis.call('SET', idem, id .. '|' .. fingerprint, 'PX', ARGV[5]) end
return {'created', id}
