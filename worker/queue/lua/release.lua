-- KEYS: job. ARGV: P, id, token, idle_ms. Back to the queue without counting the attempt.
local key, id = KEYS[1], ARGV[2]
if not holds(key, ARGV[3]) then return 0 end
transition(key, id, 'queued')
local attempts = tonumber(redis.call('HGET', key, 'attempts'))
if attempts > 0 then redis.call('HSET', key, 'attempts', attempts - 1) end
redis.call('HSET', key, 'progress_step', 0)
redis.call('HDEL', key, 'lease_token')
local s = redis.call('HMGET', key, 'stream', 'entry_id', 'worker_id')
redis.call('XCLAIM', s[1], 'workers', s[3], 0, s[2], 'IDLE', ARGV[4], 'JUSTID')
return 1
