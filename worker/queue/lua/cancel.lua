-- KEYS: job. ARGV: P, id, now, expires_at, record_ttl_s.
local key, id = KEYS[1], ARGV[2]
local status = redis.call('HGET', key, 'status')
if status == 'queued' then
  finish(key, id, 'canceled', ARGV[3], ARGV[4], ARGV[5], 'canceled', 'canceled before it started')
elseif status == 'running' then
  redis.call('HSET', key, 'cancel_requested', 1)
end
return status
